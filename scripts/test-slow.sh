#!/usr/bin/env bash
# The acceptance tests too slow for the everyday test command (each takes a minute or more in a debug
# build): the tests marked `#[ignore = "acceptance run ..."]`, from the build scripts/test.sh made.
# CI runs this after scripts/test.sh. The other ignored tests are measuring runs that print tables
# (run them by name, in release).
set -euo pipefail
cd "$(dirname "$0")/.."
# binary:test, one per slow test.
SLOW=(
    integration:selfcal_dac::the_designed_currents_dac_error_is_counted_in_the_sd
    integration:selfcal_mapping::the_mapping_as_information_beats_the_mapping_and_the_reference_check_is_honest
    integration:selfcal_currents::the_designed_currents_as_unknowns_take_the_dacs_error_out_of_the_estimates
    integration:selfcal_mapping::from_the_cad_geometry_a_continuation_in_the_degree_converges
    integration:independent_labs::self_calibration_from_an_lmax_6_mapping_model_beats_the_mapping_with_honest_sd
    integration:coil_scales::clean_lab_exact_placements_no_worse_with_scales
    integration:uncertainty::estimated_point_share_with_coil_scales_is_honest_on_the_paper_lab
    cli:cli::demo_seeds_tabulates_the_paper_rows_and_paper_realistic_lands_within_30_percent
    cli:cli::demo_compare_presets_puts_both_labs_and_refinement_side_by_side
    cli:coil_scales_cli::drive_amplitudes_size_each_drives_realisation_error
    cli:selfcal_dac_cli::current_sd_fits_the_designed_currents_and_the_estimates_move_nearer_the_truth
    cli:selfcal_cli::sessions_from_the_channels_table_get_their_own_coil_currents
)
if cargo nextest --version >/dev/null 2>&1; then
    filter=""
    for t in "${SLOW[@]}"; do filter+="${filter:+ | }test(=${t#*:})"; done
    cargo nextest run --workspace --no-fail-fast --run-ignored only -E "$filter"
else
    for t in "${SLOW[@]}"; do
        cargo test --workspace --test "${t%%:*}" -- --ignored --exact "${t#*:}"
    done
fi
