//! The criterion benchmarks of coilcal live in `benches/` (`cargo bench -p coilcal-bench-bench`, or
//! `--bench core` for the core fits alone); this library is empty. They are a crate of their own so
//! that building the tests never compiles criterion.
