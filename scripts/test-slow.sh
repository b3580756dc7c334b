#!/usr/bin/env bash
# The acceptance tests too slow for the everyday test command (each takes a minute or more in a debug
# build): the tests marked `#[ignore = "acceptance run ..."]`, from the build scripts/test.sh made.
# CI runs this after scripts/test.sh. The other ignored tests are measuring runs that print tables
# (run them by name, in release).
set -euo pipefail
cd "$(dirname "$0")/.."
SLOW='test(=selfcal_dac::the_designed_currents_dac_error_is_counted_in_the_sd)
    | test(=coil_scales::clean_lab_exact_placements_no_worse_with_scales)
    | test(=cli::demo_seeds_tabulates_the_paper_rows_and_paper_realistic_lands_within_30_percent)
    | test(=cli::demo_compare_presets_puts_both_labs_and_refinement_side_by_side)'
if cargo nextest --version >/dev/null 2>&1; then
    cargo nextest run --workspace --no-fail-fast --run-ignored only -E "$SLOW"
else
    cargo test --workspace --test integration -- --ignored --exact \
        selfcal_dac::the_designed_currents_dac_error_is_counted_in_the_sd \
        coil_scales::clean_lab_exact_placements_no_worse_with_scales
    cargo test --workspace --test cli -- --ignored --exact \
        cli::demo_seeds_tabulates_the_paper_rows_and_paper_realistic_lands_within_30_percent \
        cli::demo_compare_presets_puts_both_labs_and_refinement_side_by_side
fi
