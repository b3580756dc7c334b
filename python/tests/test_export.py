"""The MNE exports' refusals from Python: the library's checks, with Python's own hint, and nothing
written on refusal. (The files' reading by MNE itself is tested in test_mne.py.)"""

import numpy as np
import pytest

import coilcal

GAINS = [2.0e9, 2.1e9, 2.2e9, np.nan]  # V/T; the last channel failed


def calibration(tmp_path, names=("S1-bx", "S1-by", "S2-bx", "S2-by"), gains=GAINS):
    lines = ["channel\tsensor\tx\ty\tz\tnx\tny\tnz\tgain\tstatus"]
    for k, (n, g) in enumerate(zip(names, gains)):
        axis = "1\t0\t0" if k % 2 == 0 else "0\t1\t0"
        status = "ok" if k < 3 else "poor-fit"
        lines.append(f"{n}\tS{k // 2 + 1}\t{0.1 * (k // 2)}\t0\t0.05\t{axis}\t{'n/a' if np.isnan(g) else g}\t{status}")
    path = tmp_path / "calibration.tsv"
    path.write_text("\n".join(lines) + "\n")
    return coilcal.read_calibration(path)


def factors(path):
    return [float(line.split()[-1]) for line in path.read_text().splitlines()]


def test_fine_calibration_refuses_a_nominal_gain_in_v_per_nt(tmp_path):
    cal = calibration(tmp_path)
    out = tmp_path / "sss_cal.dat"
    with pytest.raises(ValueError, match=r"S1-bx \(gain 2\.000e9 V/T, factor 1\.350e-9\)") as e:
        coilcal.write_fine_calibration(out, cal, 2.7)
    assert "V/nT" in str(e.value) and "allow_large_factors=True" in str(e.value)
    assert "--" not in str(e.value)
    # Allowed or not, a factor six decimals write as 0.000000 is refused.
    with pytest.raises(ValueError, match="written 0.000000"):
        coilcal.write_fine_calibration(out, cal, 2.7, allow_large_factors=True)
    assert not out.exists()


def test_fine_calibration_writes_large_factors_only_when_allowed(tmp_path):
    cal = calibration(tmp_path)
    out = tmp_path / "sss_cal.dat"
    with pytest.raises(ValueError, match="3 fine-calibration factors"):
        coilcal.write_fine_calibration(out, cal, 5e9)
    assert not out.exists()
    r = coilcal.write_fine_calibration(out, cal, 5e9, allow_large_factors=True)
    assert [n for n, _ in r["large"]] == ["S1-bx", "S1-by", "S2-bx"]
    np.testing.assert_allclose(factors(out), [5e9 / g for g in GAINS[:3]], rtol=0, atol=5e-7)
    r = coilcal.write_fine_calibration(out, cal, 3e9)
    assert r["large"] == []
    np.testing.assert_allclose(factors(out), [3e9 / g for g in GAINS[:3]], rtol=0, atol=5e-7)


@pytest.mark.parametrize("gain", [0.0, -2e9])
def test_fine_calibration_refuses_gains_that_are_not_positive(tmp_path, gain):
    cal = calibration(tmp_path, gains=[2.0e9, gain, 2.2e9, np.nan])
    out = tmp_path / "sss_cal.dat"
    for allow in (False, True):
        with pytest.raises(ValueError, match=r"not a positive finite number of V/T: S1-by \(gain "):
            coilcal.write_fine_calibration(out, cal, 2e9, allow_large_factors=allow)
    assert not out.exists()


def test_fine_calibration_refuses_names_that_are_one_without_whitespace(tmp_path):
    cal = calibration(tmp_path, names=("S1A bx", "S1-by", "S1Ab x", "S2-by"))
    out = tmp_path / "sss_cal.dat"
    with pytest.raises(ValueError, match="`S1A bx` and `S1Ab x` both become `S1Abx`"):
        coilcal.write_fine_calibration(out, cal, 2e9)
    assert not out.exists()


def test_export_fil_rewrites_good_and_bad_and_refuses_degenerate_fiducials(tmp_path):
    cal = calibration(tmp_path)
    root = tmp_path / "rec"
    channels = tmp_path / "rec_channels.tsv"
    text = "name\ttype\tstatus\nS1-X\tMEGMAG\tbad\nS1-Y\tMEGMAG\tbad\nS2-X\tMEGMAG\tgood\nS2-Y\tMEGMAG\tgood\n"
    channels.write_text(text)
    on_a_line = np.array([[0.0, 0.0, 0.05], [-0.07, 0.0, 0.05], [0.07, 0.0, 0.05]])
    with pytest.raises(ValueError, match="define no head frame: nas, lpa and rpa are on one line"):
        coilcal.export_fil(root, cal, fiducials=on_a_line)
    assert channels.read_text() == text
    assert not (tmp_path / "rec_positions.tsv").exists()
    r = coilcal.export_fil(root, cal)
    assert r["marked_good"] == ["S1-X", "S1-Y", "S2-X"]
    assert [n for n, _ in r["marked_bad"]] == ["S2-Y"]
    assert r["changed"] == [("S1-X", "bad", "good"), ("S1-Y", "bad", "good"), ("S2-Y", "good", "bad")]
    assert channels.read_text() == text.replace("X\tMEGMAG\tbad", "X\tMEGMAG\tgood").replace(
        "S1-Y\tMEGMAG\tbad", "S1-Y\tMEGMAG\tgood").replace("S2-Y\tMEGMAG\tgood", "S2-Y\tMEGMAG\tbad")
