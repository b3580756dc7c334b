#!/usr/bin/env bash
# Regenerates docs/VALIDATION.md: builds coilcal in release once, runs the project's own measuring
# commands (the demo, the acceptance examples of crates/coilcal/examples, optionally the benches) and
# writes their outputs verbatim, each section stamped with its commit, date and run time, under a
# header that names the machine. The file is generated; never edit it by hand.
#
# Usage: bash scripts/validation.sh [SECTION...]
#   Sections (run in this order; default: every one but bench):
#     demo      coilcal demo on the paper preset: the printed summary
#     seeds     coilcal demo --preset paper-realistic|paper --seeds 2022-2026: seeds.tsv, the summary
#     halo      coilcal demo --preset halo: geometric coil models, drawn / refined / true
#     refine    example refine_acceptance: placement refinement, 3 seeds
#     scales    example scales_acceptance on LAB=paper, realistic, clean: coil scales, 5 seeds
#     finalfit  example final_fit_choice: --final-fit all / single-coils / auto, 5 seeds
#     joint     example joint_separate: joint against separate OPM fits, one error source at a time
#     selfcal   example selfcal_acceptance on the paper lab's array (SC_ARRAYS=paper), seed 2022, and at
#               lmax 5 with the mapping as information (single coils, then with designed excitations);
#               example selfcal_independent on 6 independent labs, mapping models at lmax 5 and 6
#     bench     cargo bench -p coilcal-bench --bench core, then the medians of every criterion run found
#   Sections not asked for are kept as they are in the existing docs/VALIDATION.md.
# Environment: VALIDATION_WORK (scratch folder, default target/validation), SELFCAL_ARRAYS (the
# self-calibration arrays, default `paper`; `paper,100,200,300` adds the helmets, much slower).
set -euo pipefail
cd "$(dirname "$0")/.."

OUT=docs/VALIDATION.md
ORDER=(demo seeds halo refine scales finalfit joint selfcal bench)
DEFAULT=(demo seeds halo refine scales finalfit joint selfcal)

if [ "$#" -gt 0 ] && { [ "$1" = "-h" ] || [ "$1" = "--help" ]; }; then
    sed -n '2,22p' "$0" | sed 's/^# \{0,1\}//'
    exit 0
fi
SECTIONS=("$@")
[ "${#SECTIONS[@]}" -eq 0 ] && SECTIONS=("${DEFAULT[@]}")
for s in "${SECTIONS[@]}"; do
    case " ${ORDER[*]} " in
        *" $s "*) ;;
        *) echo "validation.sh: unknown section \`$s\`; sections: ${ORDER[*]}" >&2; exit 2 ;;
    esac
done
wanted() { case " ${SECTIONS[*]} " in *" $1 "*) return 0 ;; *) return 1 ;; esac; }

WORK=${VALIDATION_WORK:-target/validation}
rm -rf "$WORK"
mkdir -p "$WORK/frag"
COMMIT=$(git rev-parse --short HEAD)
git diff --quiet HEAD -- crates python Cargo.toml Cargo.lock 2>/dev/null || COMMIT="$COMMIT (with uncommitted changes)"
NOW() { date -u '+%Y-%m-%d %H:%M UTC'; }

# ---- build once
needs_examples=0
for s in refine scales finalfit joint selfcal; do wanted "$s" && needs_examples=1; done
echo "== building in release" >&2
t0=$(date +%s)
cargo build --release --quiet -p coilcal-cli
[ "$needs_examples" -eq 1 ] && cargo build --release --quiet -p coilcal --examples
echo "   built in $(( $(date +%s) - t0 )) s" >&2
BIN=$PWD/target/release/coilcal
EX=$PWD/target/release/examples

# ---- helpers
# fence FILE: the file's text verbatim in a text block (nothing when it is empty).
fence() {
    if [ -s "$1" ]; then
        printf '```text\n'
        cat "$1"
        printf '```\n\n'
    fi
}
# tsv_table FILE: a tab-separated table as a Markdown table.
tsv_table() {
    awk -F'\t' '{
        line = "|"; for (i = 1; i <= NF; i++) line = line " " $i " |"; print line
        if (NR == 1) { line = "|"; for (i = 1; i <= NF; i++) line = line "---|"; print line }
    }' "$1"
    echo
}
# run NAME CMD...: runs CMD with stdout and stderr captured in $WORK/NAME.out / .err; the command's
# exit status is written beside them and printed in the section when it is not 0.
run() {
    local name=$1; shift
    echo "   \$ $*" >&2
    set +e
    "$@" >"$WORK/$name.out" 2>"$WORK/$name.err"
    echo $? >"$WORK/$name.rc"
    set -e
}
# show NAME TITLE: the captured output of run NAME, stdout then stderr.
show() {
    local name=$1 title=$2 rc
    rc=$(cat "$WORK/$name.rc")
    printf '%s\n\n' "$title"
    [ "$rc" -ne 0 ] && printf '**The command ended with exit status %s.**\n\n' "$rc"
    fence "$WORK/$name.out"
    if [ -s "$WORK/$name.err" ]; then
        printf 'Its standard error (warnings and diagnostics):\n\n'
        fence "$WORK/$name.err"
    fi
}

# ---- sections: each writes Markdown to stdout
section_demo() {
    echo "The paper's experiment on the simulated lab (\`--preset paper\`, its default seed): each row with the"
    echo "paper's value beside the simulated one. \`coilcal demo\` writes its figures and \`report.html\` too."
    echo
    run demo "$BIN" demo -o "$WORK/demo"
    show demo '`coilcal demo -o DIR`:'
}

section_seeds() {
    echo "The demo's rows that carry a paper value, over five seeds, on both paper presets: \`paper\` (the"
    echo "experiment as published) and \`paper-realistic\` (the error sources the paper names, at the sizes it"
    echo "gives or implies). One seed is one simulated lab; the paper's values are one real lab's, so a preset"
    echo "is judged by its mean over seeds (\`mean/paper\`). \`paper\` leaves out most of the real lab's error"
    echo "sources, so its errors are far below the paper's; \`paper-realistic\` is the preset to compare."
    echo
    local preset
    for preset in paper-realistic paper; do
        run "seeds-$preset" "$BIN" demo --preset "$preset" --seeds 2022-2026 -o "$WORK/seeds-$preset"
        if [ -s "$WORK/seeds-$preset/seeds.tsv" ]; then
            printf '### `%s`: seeds.tsv\n\n' "$preset"
            tsv_table "$WORK/seeds-$preset/seeds.tsv"
        fi
        show "seeds-$preset" "\`coilcal demo --preset $preset --seeds 2022-2026 -o DIR\`:"
    done
}

section_halo() {
    echo "Small coils near the sensors (\`--preset halo\`): the array calibrated with the coils' drawn geometry,"
    echo "with the geometry refined from a mapping (\`fit-geometry\`), and with the true geometry."
    echo
    run halo "$BIN" demo --preset halo -o "$WORK/halo"
    show halo '`coilcal demo --preset halo -o DIR`:'
}

section_refine() {
    echo "Placement refinement (\`fit-model --refine-placements\`, with and without \`--refine-sensor\`) on the"
    echo "paper lab, at several sizes of the mapping's placement errors: RMS position errors of the fluxgate"
    echo "validation and of the OPMs after a rigid alignment to the truth, and their ratio to the plain fit."
    echo
    run refine "$EX/refine_acceptance" 3
    show refine '`cargo run --release -p coilcal --example refine_acceptance 3`:'
}

section_scales() {
    echo "Coil-current scales (\`calibrate --coil-scales\`) with and without placement refinement, as ratios to"
    echo "the plain calibration (RMS position error after a rigid alignment, fluxgate / OPM). \`clean\` is the"
    echo "paper lab whose only error is the mapping's placements."
    echo
    for lab in paper realistic clean; do
        run "scales-$lab" env LAB=$lab "$EX/scales_acceptance" 5
        show "scales-$lab" "\`LAB=$lab cargo run --release -p coilcal --example scales_acceptance 5\`:"
    done
}

section_finalfit() {
    echo "Which responses the final fit uses (\`calibrate --final-fit\`, \`--designed-tilt\`, \`--tilt-gain\`),"
    echo "against the simulator's truth: RMS position error after a rigid alignment, \`ok\` channels, and the RMS"
    echo "z of the \`ok\` channels' positions (1 is honest)."
    echo
    run finalfit "$EX/final_fit_choice" 5
    show finalfit '`cargo run --release -p coilcal --example final_fit_choice 5`:'
}

section_joint() {
    echo "The joint OPM fit (a cell's two channels share a position) against the separate one on"
    echo "\`paper-realistic\`, with each error source removed in turn (\`realistic-X\`) and alone (\`only-X\`)."
    echo
    run joint "$EX/joint_separate" 3
    show joint '`cargo run --release -p coilcal --example joint_separate 3`:'
}

section_selfcal() {
    local arrays=${SELFCAL_ARRAYS:-paper}
    echo "Array self-calibration (\`self-calibrate\`) beside the mapping-based calibration of the same responses:"
    echo "RMS position, axis and gain errors of the free channels against the truth, per number of reference"
    echo "channels, and how honest the sd are (RMS z-score: error / sd; 1 is honest)."
    echo
    run selfcal env SC_ARRAYS="$arrays" "$EX/selfcal_acceptance" 2022
    show selfcal "\`SC_ARRAYS=$arrays cargo run --release -p coilcal --example selfcal_acceptance 2022\`:"
    echo "At the mapping model's own degree (lmax 5) the mapping enters as information (a prior on the"
    echo "coefficients), on the paper lab's single-coil responses and with its designed excitations too:"
    echo
    run selfcal5s env SC_ARRAYS=paper SC_LMAX=5 SC_REFS=2,3,4,6 SC_SINGLE=1 "$EX/selfcal_acceptance" 2022
    show selfcal5s '`SC_ARRAYS=paper SC_LMAX=5 SC_REFS=2,3,4,6 SC_SINGLE=1 cargo run --release -p coilcal --example selfcal_acceptance 2022`:'
    run selfcal5 env SC_ARRAYS=paper SC_LMAX=5 SC_REFS=2,3,4,6 "$EX/selfcal_acceptance" 2022
    show selfcal5 '`SC_ARRAYS=paper SC_LMAX=5 SC_REFS=2,3,4,6 cargo run --release -p coilcal --example selfcal_acceptance 2022`:'
    echo "On the independent labs (random coil sets, probes and OPM arrays that nothing was tuned on; 6 labs"
    echo "per row), from the mapping model at lmax 5 and at lmax 6, the self-calibration at the model's degree:"
    echo
    run selfcal_ind5 env SCI_REFS=2,3,6 "$EX/selfcal_independent" 6
    show selfcal_ind5 '`SCI_REFS=2,3,6 cargo run --release -p coilcal --example selfcal_independent 6`:'
    run selfcal_ind6 env SCI_LMAX=6 SCI_REFS=2,3,6 "$EX/selfcal_independent" 6
    show selfcal_ind6 '`SCI_LMAX=6 SCI_REFS=2,3,6 cargo run --release -p coilcal --example selfcal_independent 6`:'
}

section_bench() {
    echo "Criterion medians of \`cargo bench -p coilcal-bench --bench core\`, and of any other bench of"
    echo "\`cargo bench -p coilcal-bench\` whose results are in \`target/criterion\` (the date each was measured beside it)."
    echo
    run bench cargo bench --quiet -p coilcal-bench --bench core
    [ "$(cat "$WORK/bench.rc")" -ne 0 ] && show bench '`cargo bench -p coilcal-bench --bench core` failed:'
    echo "| benchmark | median | measured |"
    echo "|---|---|---|"
    find target/criterion -path '*/new/estimates.json' 2>/dev/null | sort | while read -r f; do
        id=${f#target/criterion/}
        id=${id%/new/estimates.json}
        ns=$(jq '.median.point_estimate' "$f")
        when=$(date -u -r "$f" '+%Y-%m-%d')
        awk -v id="$id" -v ns="$ns" -v when="$when" 'BEGIN {
            if (ns >= 1e9) v = sprintf("%.3g s", ns / 1e9)
            else if (ns >= 1e6) v = sprintf("%.3g ms", ns / 1e6)
            else if (ns >= 1e3) v = sprintf("%.3g µs", ns / 1e3)
            else v = sprintf("%.3g ns", ns)
            printf "| `%s` | %s | %s |\n", id, v, when }'
    done
    echo
}

# ---- assemble: the header, then every section in order, new or kept from the existing file. Called
# after each section, so that an interrupted run keeps what it measured.
assemble() {
    local s cpu
    cpu=$(grep -m1 'model name' /proc/cpuinfo 2>/dev/null | sed 's/.*: //' || true)
    {
        echo "# Validation"
        echo
        echo "<!-- Generated by scripts/validation.sh. Do not edit by hand. -->"
        echo "Generated by \`bash scripts/validation.sh\`; do not edit by hand. Regenerate every section with"
        echo "\`bash scripts/validation.sh\`, or some of them with \`bash scripts/validation.sh SECTION...\`."
        echo "Sections: ${ORDER[*]} (\`bash scripts/validation.sh --help\` says what each runs; \`bench\` only"
        echo "when asked). Every number below is the verbatim output of one of the project's own commands, run on"
        echo "the simulated labs of \`coilcal_sim\`, whose truth is known. Each section names the commit it was"
        echo "measured at, when it finished and how long it took."
        echo
        echo "Last generated at commit ${COMMIT}, $(NOW), on $(nproc) cores (${cpu:-unknown CPU})."
        echo
        for s in "${ORDER[@]}"; do
            if [ -f "$WORK/frag/$s.md" ]; then
                cat "$WORK/frag/$s.md"
            elif [ -f "$OUT" ]; then
                awk -v s="$s" '$0 == "<!-- section " s " -->" {on = 1} on {print} $0 == "<!-- end " s " -->" {on = 0}' "$OUT"
            fi
            echo
        done
    } >"$WORK/VALIDATION.md"
    # One blank line between blocks, none at the end.
    cat -s "$WORK/VALIDATION.md" | sed -e :a -e '/^\n*$/{$d;N;ba' -e '}' >"$OUT"
    echo "wrote $OUT" >&2
}

# ---- run the asked sections
for s in "${SECTIONS[@]}"; do
    echo "== $s" >&2
    t0=$(date +%s)
    body=$("section_$s")
    dt=$(( $(date +%s) - t0 ))
    {
        echo "<!-- section $s -->"
        echo "## $s"
        echo
        echo "_Measured at commit ${COMMIT}, finished $(NOW), in ${dt} s._"
        echo
        printf '%s\n' "$body"
        echo
        echo "<!-- end $s -->"
    } >"$WORK/frag/$s.md"
    echo "   $s: ${dt} s" >&2
    assemble
done

