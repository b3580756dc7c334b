"""Calibrate the simulated lab of the paper from Python, put the calibration into an mne.Info, compare
the forward fields of the phantom dipoles with the CAD and calibrated geometry, and plot the sensors.

    coilcal simulate -o coilcal-demo/dataset          # or `coilcal demo`, which writes it too
    python examples/python/calibrate_and_forward.py coilcal-demo/dataset

Writes `calibrated_sensors.png` beside the dataset.
"""

import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import mne  # noqa: E402
import numpy as np  # noqa: E402

import coilcal  # noqa: E402
import coilcal.mne  # noqa: E402

data = Path(sys.argv[1] if len(sys.argv) > 1 else "coilcal-demo/dataset")

# 1. Coil models from the fluxgate mapping (Eq. 4), then the calibration (Eqs. 5-6 and 2).
model = coilcal.fit_model(coilcal.read_mapping(data / "mapping.tsv"), lmax=5)
channels = coilcal.read_channels(data / "channels.tsv")
cal = coilcal.calibrate(model, coilcal.read_responses(data / "responses.tsv"), sensors=channels)
print(cal)
truth = coilcal.read_calibration(data / "truth.tsv")
for name, est in (("CAD", channels), ("calibrated", cal)):
    c = coilcal.compare(est, truth)
    print(f"{name:>10}: position RMS {c['position_stats'][1] * 1e3:.2f} mm, "
          f"axis RMS {np.degrees(c['angle_stats'][1]):.2f} deg")

# 2. An Info of the recording (here a blank OPM Info with FIL-style names: S1A-X for our S1A-bx) with
#    the calibration's geometry applied: positions, axes, OPM coil type, failed channels bad (with their
#    CAD position). An Info has no data: for a Raw, coilcal.mne.apply_calibration_to_raw(raw, cal,
#    nominal_gain=2.7e9, channels=channels) also puts the gains on the data.
names = [n.replace("-b", "-").upper() for n in cal.channels]


def blank_info():
    # create_info knows no OPM type: its "mag" is a Vectorview SQUID magnetometer (coil type 3024). Give
    # the channels the coil type of MNE's own OPM readers (QuSpin Gen2, as read_raw_fil), as a reader of
    # the recording would; apply_calibration sets it too.
    info = mne.create_info(names, 1000.0, "mag")
    with info._unlock():
        info["dev_head_t"] = mne.transforms.Transform("meg", "head")  # the device frame as head frame
        for ch in info["chs"]:
            ch["coil_type"] = mne.io.constants.FIFF.FIFFV_COIL_QUSPIN_ZFOPM_MAG2
    return info


info = coilcal.mne.apply_calibration(blank_info(), cal, channels=channels)

# 3. Forward fields of the phantom dipoles with the calibrated and the CAD geometry, against the truth.
dips = coilcal.read_dipoles(data / "phantom_truth.tsv")
sphere = mne.make_sphere_model(r0=(0.01, -0.12, 0.05), head_radius=None)
amp = np.linalg.norm(dips.moments, axis=1)
dipole = mne.Dipole(np.zeros(len(amp)), dips.positions, amp, dips.moments / amp[:, None], np.ones(len(amp)))


def forward(i):
    fwd, _ = mne.make_forward_dipole(dipole, sphere, i, verbose="error")
    return fwd["sol"]["data"] * amp


f_true = forward(coilcal.mne.apply_calibration(blank_info(), truth, verbose="error"))
cad_cal = coilcal.Calibration(channels.channels, channels.sensors, channels.positions, channels.orientations,
                              truth.gains, *([np.zeros(len(truth))] * 4), ["ok"] * len(truth))
f_cad = forward(coilcal.mne.apply_calibration(blank_info(), cad_cal, verbose="error"))
f_cal = forward(info)
for name, f in (("CAD", f_cad), ("calibrated", f_cal)):
    print(f"{name:>10}: forward error {np.linalg.norm(f - f_true) / np.linalg.norm(f_true):.2%}")

# 4. The calibrated sensors (MNE's own layout of the channels' loc) and their axes.
fig = plt.figure(figsize=(10, 4.5))
ax = fig.add_subplot(1, 2, 1, projection="3d")
p = cal.positions[cal.ok] * 1e3
o = cal.orientations[cal.ok]
ax.scatter(*channels.positions.T * 1e3, s=8, c="0.6", label="CAD")
ax.scatter(*p.T, s=10, c="C0", label="calibrated")
ax.quiver(*p.T, *o.T, length=6, color="C0", linewidth=0.6)
ax.scatter(*dips.positions.T * 1e3, s=20, c="C3", marker="^", label="phantom dipoles")
ax.set(xlabel="x (mm)", ylabel="y (mm)", zlabel="z (mm)", title="Calibrated OPM array")
ax.legend(loc="upper left", fontsize=8)
ax2 = fig.add_subplot(1, 2, 2)
mne.viz.plot_sensors(info, kind="topomap", axes=ax2, show=False, show_names=False)
ax2.set_title("mne.viz.plot_sensors")
out = data / "calibrated_sensors.png"
fig.savefig(out, dpi=110, bbox_inches="tight")
print(f"wrote {out}")
