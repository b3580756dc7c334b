"""From raw recordings to calibrated MNE-Python data and dipole fits, in Python only.

A notebook in script form (each `# %%` is a cell): simulate the paper's lab, read its coil recordings
as an mne.io.Raw, lock in the coil responses from the Raw, calibrate, apply the calibration to the
Raw (geometry, OPM coil type, bads and the gains on the data), then fit current dipoles in MNE with
the CAD and with the calibrated geometry, and draw the errors.

    python examples/python/recording_to_dipoles.py [OUTPUT_FOLDER]

Writes the simulated dataset and `dipole_errors.png` into OUTPUT_FOLDER (default `coilcal-example`).
Units: SI throughout (m, T, A, V, s, Hz); the recordings are in V, scaled to T by a nominal gain as an
acquisition system's reader would.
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

out = Path(sys.argv[1] if len(sys.argv) > 1 else "coilcal-example")
NOMINAL_GAIN = 2.7e9  # V/T: the gain the acquisition scaled the data to tesla with

# %% 1. Simulate the paper's lab: a fluxgate mapping, the OPM array's recordings, the truth.
data = coilcal.simulate(out / "dataset", seed=2022, verbose="warning").folder
rec = data / "recordings"


def as_raw(*names):
    """Recordings of one schedule side by side as one mne.io.Raw in tesla (OPM channels), as a
    reader of the acquisition system would give them; and their drive schedule."""
    recs = [coilcal.read_recording(rec / f"{n}.npy") for n in names]
    info = mne.create_info(sum((r["channels"] for r in recs), []), recs[0]["sfreq"], "mag")
    with info._unlock():
        info["dev_head_t"] = mne.transforms.Transform("meg", "head")  # the device frame as head frame
    raw = mne.io.RawArray(np.vstack([r["data"] for r in recs]) / NOMINAL_GAIN, info, verbose="error")
    return raw, recs[0]["schedule"]


# %% 2. Lock-in of the coil responses from the Raw (the B_x and B_y sessions side by side). The
#    tesla data are multiplied by the nominal gain, so the responses are in V/A.
coils_raw, coil_schedule = as_raw("opm_bx_coils", "opm_by_coils")
responses = coilcal.lockin(coils_raw, coil_schedule, nominal_gain=NOMINAL_GAIN, verbose="warning")

# %% 3. Coil models from the mapping (Eq. 4), then the calibration (Eqs. 5-6 and 2).
model = coilcal.fit_model(coilcal.read_mapping(data / "mapping.tsv"), lmax=5, verbose="warning")
channels = coilcal.read_channels(data / "channels.tsv")
cal = coilcal.calibrate(model, responses, sensors=channels, verbose="warning")
truth = coilcal.read_calibration(data / "truth.tsv")
for name, est in (("CAD", channels), ("calibrated", cal)):
    c = coilcal.compare(est, truth)
    print(f"{name:>10}: sensor position RMS {c.position_stats.rms * 1e3:.2f} mm, "
          f"axis RMS {np.degrees(c.angle_stats.rms):.2f} deg")

# %% 4. A recording of brain-like sources: nine current dipoles of 100 nAm (as a phantom's) at the
#    phantom's positions, each a 20 Hz burst of 0.5 s, seen by the array's true geometry and gains
#    (MNE's forward model of the true sensors), with OPM noise of 15 fT/sqrt(Hz); in V, then scaled
#    to T with the nominal gain as a reader would.
dips = coilcal.read_dipoles(data / "phantom_truth.tsv")
sphere = mne.make_sphere_model(r0=(0.01, -0.12, 0.05), head_radius=None, verbose="error")
sources = mne.Dipole(np.zeros(len(dips)), dips.positions, np.full(len(dips), 100e-9),
                     dips.moments / np.linalg.norm(dips.moments, axis=1)[:, None], np.ones(len(dips)))
blank = mne.create_info(truth.channels, 1000.0, "mag")
with blank._unlock():
    blank["dev_head_t"] = mne.transforms.Transform("meg", "head")
true_info = coilcal.mne.apply_calibration(blank, truth, verbose="error")
fwd, _ = mne.make_forward_dipole(sources, sphere, true_info, verbose="error")
fields = fwd["sol"]["data"] * 100e-9  # T at each channel for each source (n_channels, n_sources)
sfreq, burst = 1000.0, 0.5
t = np.arange(int(len(dips) * burst * sfreq)) / sfreq
schedule = [dict(name=s, start=k * burst, stop=(k + 1) * burst, frequency=20.0, amplitude=1.0)
            for k, s in enumerate(dips.sources)]
volts = np.zeros((len(truth), len(t)))
for k, d in enumerate(schedule):
    on = (t >= d["start"]) & (t < d["stop"])
    volts[:, on] = truth.gains[:, None] * fields[:, [k]] * np.sin(2 * np.pi * 20.0 * t[on])
rng = np.random.default_rng(0)
volts += truth.gains[:, None] * rng.normal(scale=15e-15 * np.sqrt(sfreq / 2), size=volts.shape)
brain_raw = mne.io.RawArray(volts / NOMINAL_GAIN, blank, verbose="error")

# %% 5. The recording with the CAD geometry and with the calibration applied (positions, axes, OPM
#    coil type, failed channels bad, and each channel's data times nominal / calibrated gain); each
#    source's field (T) by lock-in from the Raw, then MNE's dipole fit with either geometry.
n = len(channels.channels)
cad = coilcal.Calibration(channels.channels, channels.sensors, channels.positions, channels.orientations,
                          np.full(n, NOMINAL_GAIN), *([np.zeros(n)] * 4), ["ok"] * n)
raws = {
    "CAD": coilcal.mne.apply_calibration_to_raw(brain_raw, cad, NOMINAL_GAIN, verbose="error"),
    "calibrated": coilcal.mne.apply_calibration_to_raw(brain_raw, cal, NOMINAL_GAIN, channels=channels,
                                                       verbose="error"),
}
errors = {}
for name, raw in raws.items():
    seen = coilcal.lockin(raw, schedule, verbose="warning")  # T per unit drive: the field's amplitude
    evoked = mne.EvokedArray(seen.values, raw.info, tmin=0.0, verbose="error")
    cov = mne.make_ad_hoc_cov(raw.info, std=dict(mag=1e-15), verbose="error")
    fit, _ = mne.fit_dipole(evoked, cov, sphere, verbose="error")
    errors[name] = np.linalg.norm(fit.pos - dips.positions, axis=1)
    print(f"{name:>10}: dipole position error {np.sqrt(np.mean(errors[name] ** 2)) * 1e3:.2f} mm RMS "
          f"over {len(dips)} sources")

# %% 6. A figure: each source's position error with either geometry.
fig, ax = plt.subplots(figsize=(6, 3.5))
x = np.arange(len(dips))
for k, (name, err) in enumerate(errors.items()):
    ax.bar(x + (k - 0.5) * 0.4, err * 1e3, width=0.4, label=name)
ax.set_xticks(x, dips.sources)
ax.set_ylabel("dipole position error (mm)")
ax.set_title("MNE dipole fits: CAD vs calibrated geometry")
ax.legend()
fig.tight_layout()
fig.savefig(out / "dipole_errors.png", dpi=100)
print(f"wrote {out / 'dipole_errors.png'}")
