"""The core API: the same results as the command line on the same files, physics and truth, and
errors that name the place."""

import numpy as np
import pytest

import coilcal


def test_fit_model_equals_cli_bit_for_bit(dataset, cli_run, tmp_path):
    mapping = coilcal.read_mapping(dataset / "mapping.tsv")
    model = coilcal.fit_model(mapping, lmax=5)
    model.save(tmp_path / "model.json")
    assert (tmp_path / "model.json").read_bytes() == (cli_run / "model.json").read_bytes()
    # The same model from the arrays, as a user would pass them.
    again = coilcal.fit_model(
        mapping.positions, mapping.directions, mapping.values, 5,
        placements=mapping.placements, coils=mapping.coils,
    )
    assert again.to_json() == model.to_json()


def test_calibrate_equals_cli_bit_for_bit(dataset, cli_run, tmp_path):
    model = coilcal.read_model(cli_run / "model.json")
    responses = coilcal.read_responses(dataset / "responses.tsv")
    assert responses.sd is not None  # responses_sd.tsv beside it, as the CLI reads it
    cal = coilcal.calibrate(model, responses, sensors=coilcal.read_channels(dataset / "channels.tsv"))
    coilcal.write_calibration(tmp_path / "calibration.tsv", cal)
    assert (tmp_path / "calibration.tsv").read_bytes() == (cli_run / "calibration.tsv").read_bytes()
    coilcal.write_positions(tmp_path / "positions.tsv", cal)
    assert (tmp_path / "positions.tsv").read_bytes() == (cli_run / "positions.tsv").read_bytes()
    back = coilcal.read_calibration(cli_run / "calibration.tsv")
    for name in ("positions", "orientations", "gains", "sd_pos", "sd_angle", "sd_gain", "rel_residual"):
        np.testing.assert_array_equal(getattr(back, name), getattr(cal, name), err_msg=name)
    assert list(back.status) == list(cal.status)
    assert back.channels == cal.channels and back.sensors == cal.sensors


def test_calibrate_options_equal_the_cli_bit_for_bit(dataset, cli_run, cli, tmp_path):
    # --designed-tilt / --tilt-gain / --final-fit through the bindings give the CLI's file.
    for args, kwargs in [
        (["--designed-tilt", "auto", "--tilt-gain"], dict(designed_tilt="auto", tilt_gain=True)),
        (["--final-fit", "single-coils"], dict(final_fit="single-coils")),
        (["--final-fit", "all"], dict(final_fit="all")),
        (["--final-fit", "auto"], dict(final_fit="auto")),
    ]:
        cli(
            "calibrate", "--model", cli_run / "model.json", "--responses", dataset / "responses.tsv",
            "--channels", dataset / "channels.tsv", "-o", tmp_path / "cli.tsv",
            "--fit-output", tmp_path / "fit.tsv", *args,
        )
        model = coilcal.read_model(cli_run / "model.json")
        responses = coilcal.read_responses(dataset / "responses.tsv")
        cal = coilcal.calibrate(
            model, responses, sensors=coilcal.read_channels(dataset / "channels.tsv"), **kwargs
        )
        coilcal.write_calibration(tmp_path / "py.tsv", cal)
        assert (tmp_path / "py.tsv").read_bytes() == (tmp_path / "cli.tsv").read_bytes(), args
        # How each fit was made: fit.tsv's columns, its numbers as floats (NaN for n/a).
        header, *rows = [line.split("\t") for line in (tmp_path / "fit.tsv").read_text().splitlines()]
        assert [r[0] for r in rows] == cal.channels
        for k, name in enumerate(header[1:], start=1):
            column = [r[k] for r in rows]
            if name in ("final_fit", "tilt", "reason"):
                assert cal.fit[name] == column, name
            else:
                expected = [np.nan if v == "n/a" else float(v) for v in column]
                np.testing.assert_array_equal(cal.fit[name], expected, err_msg=name)
        assert set(cal.fit["final_fit"]) <= {"all", "single-coils", "-"}
    for bad in (dict(designed_tilt="yes"), dict(final_fit="single")):
        with pytest.raises(ValueError, match="must be"):
            coilcal.calibrate(model, responses, sensors=coilcal.read_channels(dataset / "channels.tsv"), **bad)
    with pytest.raises(ValueError, match="tilt_gain is the gain part"):
        coilcal.calibrate(model, responses, sensors=coilcal.read_channels(dataset / "channels.tsv"), tilt_gain=True)


def test_calibration_recovers_the_simulated_truth(dataset, cli_run):
    model = coilcal.read_model(cli_run / "model.json")
    cal = coilcal.calibrate(
        model, coilcal.read_responses(dataset / "responses.tsv"),
        sensors=coilcal.read_channels(dataset / "channels.tsv"),
    )
    truth = coilcal.read_calibration(dataset / "truth.tsv")
    cad = coilcal.read_channels(dataset / "channels.tsv")
    assert cal.ok.all(), list(zip(cal.channels, cal.status))
    c = coilcal.compare(cal, truth)
    c_cad = coilcal.compare(cad, truth)
    # Position and axis errors well below the CAD's, and the uncertainties honest (errors within
    # 3 sd for nearly all channels).
    pos_rms, cad_rms = c["position_stats"][1], c_cad["position_stats"][1]
    assert pos_rms < 1e-3 and pos_rms < 0.25 * cad_rms, (pos_rms, cad_rms)
    assert c["angle_stats"][1] < 0.3 * c_cad["angle_stats"][1]
    assert np.median(np.abs(c["gain"])) < 0.01
    per_axis = c["position"] / np.sqrt(3)
    assert np.mean(per_axis < 3 * cal.sd_pos) > 0.9


def test_model_field_is_the_basis_times_the_coefficients_and_fits_the_mapping(dataset, cli_run):
    model = coilcal.read_model(cli_run / "model.json")
    mapping = coilcal.read_mapping(dataset / "mapping.tsv")
    f = model.field(mapping.positions)
    assert f.shape == (len(mapping.positions), len(model.coils), 3)
    b = model.basis(mapping.positions)
    np.testing.assert_allclose(np.einsum("pkd,kc->pcd", b, model.coefficients), f, rtol=1e-12, atol=1e-22)
    pred = np.einsum("pcd,pd->pc", f, mapping.directions)
    nrmse = np.linalg.norm(pred - mapping.values, axis=0) / np.linalg.norm(mapping.values, axis=0)
    np.testing.assert_allclose(nrmse, model.nrmse, rtol=1e-9)
    # A field of currents is the current-weighted sum of the coils'.
    i = np.linspace(-1, 1, len(model.coils))
    np.testing.assert_allclose(model.field(mapping.positions[:3], i), np.einsum("pcd,c->pd", f[:3], i))
    # Curl-free: the finite-difference Jacobian of a coil's field is symmetric and traceless.
    p, h = mapping.positions[0], 1e-5
    jac = np.stack([(model.field([p + h * e])[0, 0] - model.field([p - h * e])[0, 0]) / (2 * h) for e in np.eye(3)], 1)
    scale = np.abs(jac).max()
    assert np.abs(jac - jac.T).max() < 1e-6 * scale and abs(np.trace(jac)) < 1e-6 * scale


def test_bad_input_raises_value_error_with_the_cli_message(dataset, tmp_path, cli):
    lines = (dataset / "mapping.tsv").read_text().splitlines()
    cells = lines[2].split("\t")
    cells[3] = "abc"
    lines[2] = "\t".join(cells)
    bad = tmp_path / "mapping.tsv"
    bad.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError) as e:
        coilcal.read_mapping(bad)
    msg = str(e.value)
    assert f"{bad}:3:4 (column `nx`)" in msg
    r = cli("fit-model", bad, "--lmax", "5", "-o", tmp_path / "m.json", check=False)
    assert r.returncode == 2 and msg in r.stderr


def test_a_mapping_in_millimetres_is_refused_in_python_words(dataset, tmp_path, cli):
    mapping = coilcal.read_mapping(dataset / "mapping.tsv")
    with pytest.raises(ValueError) as e:
        coilcal.fit_model(mapping.positions * 1e3, mapping.directions, mapping.values, 5,
                          placements=mapping.placements, coils=mapping.coils)
    msg = str(e.value)
    assert "millimetres" in msg and "1000" in msg and "check_units=False" in msg and "--" not in msg, msg
    model = coilcal.fit_model(mapping.positions * 1e3, mapping.directions, mapping.values, 5,
                              placements=mapping.placements, coils=mapping.coils, check_units=False)
    assert model.reference_radius > 1.0
    # The command line says the same in its own words.
    lines = (dataset / "mapping.tsv").read_text().splitlines()
    header = lines[0].split("\t")
    mm = [lines[0]]
    for line in lines[1:]:
        cells = line.split("\t")
        for c in ("x", "y", "z"):
            i = header.index(c)
            cells[i] = repr(float(cells[i]) * 1e3)
        mm.append("\t".join(cells))
    (tmp_path / "mm.tsv").write_text("\n".join(mm) + "\n")
    r = cli("fit-model", tmp_path / "mm.tsv", "--lmax", "5", "-o", tmp_path / "m.json", check=False)
    assert r.returncode == 2 and "millimetres" in r.stderr and "pass --no-unit-check" in r.stderr, r.stderr


def test_failed_channel_has_a_status_and_the_others_go_on(dataset, cli_run):
    model = coilcal.read_model(cli_run / "model.json")
    r = coilcal.read_responses(dataset / "responses.tsv")
    r.values[3, :] = np.nan  # a dead channel: no responses at all
    cal = coilcal.calibrate(model, r, sensors=coilcal.read_channels(dataset / "channels.tsv"), joint=False)
    assert cal.status[3] == "bad-input" and cal.messages[3]
    assert np.isnan(cal.positions[3]).all()
    assert (np.delete(cal.status, 3) == "ok").all()


def test_calibrate_from_arrays_and_the_model_check(dataset, cli_run):
    model = coilcal.read_model(cli_run / "model.json")
    r = coilcal.read_responses(dataset / "responses.tsv")
    ch = coilcal.read_channels(dataset / "channels.tsv")
    a = coilcal.calibrate(model, r.values, channels=r.channels, sensors=ch.sensors,
                          nominal=(ch.positions, ch.orientations), responses_sd=r.sd)
    b = coilcal.calibrate(model, r, sensors=ch)
    np.testing.assert_array_equal(a.positions, b.positions)
    with pytest.raises(ValueError, match="max_model_nrmse"):
        coilcal.calibrate(model, r, sensors=ch, max_model_nrmse=1e-6)
    with pytest.raises(ValueError, match="neither coils of the model"):
        coilcal.calibrate(model, r.values, channels=r.channels, excitation_names=["nope"] + r.excitations[1:])


def test_to_dataframe(dataset, cli_run):
    pd = pytest.importorskip("pandas")
    cal = coilcal.read_calibration(cli_run / "calibration.tsv")
    df = cal.to_dataframe()
    assert isinstance(df, pd.DataFrame) and len(df) == len(cal)
    np.testing.assert_array_equal(df[["x", "y", "z"]].to_numpy(), cal.positions)
    assert list(df["status"]) == list(cal.status)


def test_tables_round_trip_as_the_cli_writes_them(dataset, tmp_path):
    for name, read, write in (
        ("mapping.tsv", coilcal.read_mapping, coilcal.write_mapping),
        ("channels.tsv", coilcal.read_channels, coilcal.write_channels),
        ("responses.tsv", coilcal.read_responses, coilcal.write_responses),
    ):
        a = read(dataset / name)
        write(tmp_path / name, a)
        assert (tmp_path / name).read_bytes() == (dataset / name).read_bytes(), name
    (tmp_path / "points.tsv").write_text("x\ty\tz\n0.01\t0\t-0.02\n0\t0\t0\n")
    np.testing.assert_array_equal(coilcal.read_points(tmp_path / "points.tsv"), [[0.01, 0, -0.02], [0, 0, 0]])
