"""fit_model's placement refinement and calibrate's coil scales from Python, checked against the
truth that made the data, and the export job's outcome against the CLI's file on the same input."""

import numpy as np
import pytest

import coilcal

SHIFT_SD = 1e-3  # m, the placements' true translation errors per axis


@pytest.fixture(scope="module")
def shifted(dataset, cli_run):
    """The dataset's mapping read at poses shifted by known translations (rotations none), its
    values made by the CLI's model of the coils (the truth); half the placements and a third of the
    coils, for speed."""
    truth = coilcal.read_model(cli_run / "model.json")
    m = coilcal.read_mapping(dataset / "mapping.tsv")
    places = list(dict.fromkeys(m.placements))[::2]
    keep = np.isin(m.placements, places)
    m = coilcal.Mapping(m.positions[keep], m.directions[keep], m.values[keep], m.coils,
                        [p for p, k in zip(m.placements, keep) if k])
    rng = np.random.default_rng(7)
    shift = rng.normal(0, SHIFT_SD, (len(places), 3))
    shift -= shift.mean(axis=0)  # the refinement's gauge: mean correction zero
    index = np.array([places.index(p) for p in m.placements])
    coils = slice(0, 6)
    field = truth.field(m.positions + shift[index])[:, coils]
    values = np.einsum("pck,pk->pc", field, m.directions)
    mapping = coilcal.Mapping(m.positions, m.directions, values, list(truth.coils[coils]), m.placements)
    return mapping, truth, places, shift, coils


def test_refined_placements_recover_the_known_shifts_and_the_true_field(shifted):
    mapping, truth, places, shift, coils = shifted
    plain = coilcal.fit_model(mapping, lmax=5, verbose="error")
    refined = coilcal.fit_model(mapping, lmax=5, refine_placements=True, verbose="error")
    assert plain.refinement is None
    t = refined.refinement["placements"]
    assert t["placement"] == places
    est = np.column_stack([t["tx"], t["ty"], t["tz"]])
    # The corrections are the shifts, to a fraction of their size.
    assert np.sqrt(np.mean((est - shift) ** 2)) < 0.2 * SHIFT_SD
    # And the refined models are closer to the true fields at the mapped points.
    def error(model):
        return np.sqrt(np.mean((model.field(mapping.positions) - truth.field(mapping.positions)[:, coils]) ** 2))
    assert error(refined) < 0.5 * error(plain)
    assert refined.refinement["rms_translation"] == pytest.approx(np.sqrt(np.mean(np.sum(est**2, 1))), rel=1e-6)
    # The frame's pose, which no reading tells: the placements' pose spread over sqrt(P) per axis.
    frame_t, frame_r = refined.refinement["frame_sd"]
    expected = SHIFT_SD / np.sqrt(len(places))
    assert 0.5 * expected < frame_t < 2.0 * expected, (frame_t, expected)
    assert frame_r > 0 and refined.refinement["frame_centre"].shape == (3,)


def test_refinement_options_are_checked_naming_the_argument(shifted):
    mapping = shifted[0]
    with pytest.raises(ValueError, match="pose_prior"):
        coilcal.fit_model(mapping, refine_placements=True, pose_prior=(1e-3, 0))
    with pytest.raises(TypeError, match="sensor_prior"):
        coilcal.fit_model(mapping, refine_placements=True, refine_sensor=True, sensor_prior=None)
    with pytest.raises(ValueError, match="reference_placement"):
        coilcal.fit_model(mapping, refine_placements=True, reference_placement="nowhere")
    with pytest.raises(ValueError, match="refine_placements"):
        coilcal.fit_model(mapping, refine_sensor=True)


FACTOR = 1.04  # one coil's current, as driven, over its set value


@pytest.fixture(scope="module")
def scaled_responses(dataset):
    r = coilcal.read_responses(dataset / "responses.tsv")
    values = r.values.copy()
    values[:, r.excitations.index("coil03")] *= FACTOR
    return r, coilcal.Responses(r.channels, r.excitations, values, r.sd)


def test_coil_scales_recover_a_known_current_factor(dataset, cli_run, scaled_responses):
    model = coilcal.read_model(cli_run / "model.json")
    channels = coilcal.read_channels(dataset / "channels.tsv")
    got = []
    for responses in scaled_responses:
        cal = coilcal.calibrate(model, responses, sensors=channels, coil_scales=True, scale_prior=None,
                                verbose="error")
        s = cal.coil_scales
        got.append({(a, c): x for a, c, x in zip(s["session"], s["coil"], s["scale"])})
    # The lab's own drift cancels in the ratio of the two runs; each session's gauge (geometric
    # mean 1) spreads the factor over its coils, so coil03 against the others' mean is the factor.
    for session in {a for a, _ in got[0]}:
        ratio = {c: got[1][(a, c)] / got[0][(a, c)] for a, c in got[0] if a == session}
        others = np.exp(np.mean([np.log(v) for c, v in ratio.items() if c != "coil03"]))
        assert ratio["coil03"] / others == pytest.approx(FACTOR, abs=2e-3), session


def test_coil_scales_equal_the_clis_scales_tsv(dataset, cli_run, cli, tmp_path):
    model = coilcal.read_model(cli_run / "model.json")
    channels = coilcal.read_channels(dataset / "channels.tsv")
    responses = coilcal.read_responses(dataset / "responses.tsv")
    cal = coilcal.calibrate(model, responses, sensors=channels, coil_scales=True, scale_prior=0.02,
                            verbose="error")
    cli("calibrate", "--model", cli_run / "model.json", "--responses", dataset / "responses.tsv",
        "--channels", dataset / "channels.tsv", "--coil-scales", "--scale-prior", "2%",
        "--scales-output", tmp_path / "scales.tsv", "-o", tmp_path / "calibration.tsv")
    lines = [line.split("\t") for line in (tmp_path / "scales.tsv").read_text().splitlines()]
    header, rows = lines[0], lines[1:]
    assert sorted(cal.coil_scales) == sorted(header)
    for k, name in enumerate(header):
        col = [r[k] for r in rows]
        if name in ("session", "coil", "excitation"):
            assert cal.coil_scales[name] == col
        else:
            assert list(cal.coil_scales[name]) == [float(x) for x in col], name


def test_coil_scale_options_are_checked_naming_the_argument(dataset, cli_run):
    model = coilcal.read_model(cli_run / "model.json")
    responses = coilcal.read_responses(dataset / "responses.tsv")
    with pytest.raises(ValueError, match="coil_scales=True"):
        coilcal.calibrate(model, responses, current_sd=1e-6)
    with pytest.raises(ValueError, match="designed_scales"):
        coilcal.calibrate(model, responses, coil_scales=True, designed_scales="sometimes")
    with pytest.raises(ValueError, match="scale_prior=None"):
        coilcal.calibrate(model, responses, coil_scales=True, scale_prior=None, current_sd=1e-6)
    with pytest.raises(ValueError, match="current_sd"):
        coilcal.calibrate(model, responses, coil_scales=True, current_sd=50.0)


def test_export_outcomes_equal_the_clis_files(cli_run, cli, tmp_path):
    cal = coilcal.read_calibration(cli_run / "calibration.tsv")
    names = "".join(f"{c}\tMEGMAG\tgood\n" for c in cal.channels[:-2])
    for how in ("py", "cli"):
        (tmp_path / how).mkdir()
        (tmp_path / how / "rec_channels.tsv").write_text("name\ttype\tstatus\n" + names + "X9\tMEGMAG\tgood\n")
    r = coilcal.export_fil(tmp_path / "py" / "rec", cal, units="mm", verbose="error")
    f = coilcal.write_fine_calibration(tmp_path / "py" / "sss_cal.dat", cal, 2.7e9, verbose="error")
    cli("export", cli_run / "calibration.tsv", "--fil", tmp_path / "cli" / "rec", "--units", "mm",
        "--fine-cal", tmp_path / "cli" / "sss_cal.dat", "--nominal-gain", "2.7e9")
    for name in ("rec_positions.tsv", "rec_channels.tsv", "sss_cal.dat"):
        assert (tmp_path / "py" / name).read_bytes() == (tmp_path / "cli" / name).read_bytes(), name
    assert [k for k, _ in r["warnings"]] == ["not-in-recording", "bad-without-position"]
    assert r["unmatched"] == cal.channels[-2:]
    assert [k for k, _ in f["warnings"]] == ["calibrated-only"]
