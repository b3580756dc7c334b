#!/usr/bin/env python3
"""coilcal's lock-in against MNE-Python's cHPI amplitude fit, on one recording: time and accuracy.

A measurement tool, not a test. The recording is the lock-in speed benchmark's
(``crates/coilcal/examples/lockin_data.rs``: 48 OPM channels, 60 s at 1 kHz, 8 coils driven at once
at 23-89 Hz, the schedule cut into 240 windows of 0.25 s side by side, and the simulator's truth):

    cargo run --release -p coilcal --example lockin_data -- /tmp/lockin
    cargo build --release -p coilcal-cli -p coilcal-python
    python scripts/peers/mne_chpi.py /tmp/lockin

Timed, each in a fresh process with the thread count set before anything is imported (1 thread:
NUMBA_NUM_THREADS, OMP/OPENBLAS/MKL_NUM_THREADS and RAYON_NUM_THREADS = 1; default: unset):

- ``mne.chpi.compute_chpi_amplitudes(raw, t_step_min=0.25, t_window=0.25)`` (numba): the same 240
  windows (MNE fits windows centred on t = 0.125, 0.375, ... s, each 250 samples), its own model
  (sin and cos of each coil, the mains harmonics below f_s/3, a drift and an offset, one
  pseudo-inverse for all windows) and its projection of the external (homogeneous) field. The raw
  is built once, outside the timing: the array as 48 magnetometers on a sphere (MNE's projection
  needs their geometry), ``info["hpi_meas"]`` with the coil frequencies, ``line_freq`` 50 Hz. The
  first call (numba's compilation) is not counted.
- ``coilcal.lockin(data, sfreq, schedule, channels)`` from Python: the lock-in job on the array in
  memory (defaults: 3 mains harmonics), and with ``harmonics=6``, MNE's model (its harmonics
  50-300 Hz: 30 terms).
- ``coilcal lockin NAME.npy -o responses.tsv``: the whole command (reading the files, writing the
  five tables), wall time of the process.

Reported: the median (and min, max) of each over ``--repeats`` runs, and the ratios. Accuracy: each
method's amplitudes (V/A, per channel, coil and window) against the simulator's truth; MNE's after
its projection P of the external field, so compared with P applied to the truth (and coilcal's
projected alike for the same comparison), with the sign of each of MNE's windows (an SVD's) taken
to agree with the truth. The relative RMS error is sqrt(sum (x - truth)^2 / sum truth^2) over
channels, coils and windows.
"""

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
WINDOW = 0.25
THREAD_VARS = ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS",
               "MKL_NUM_THREADS", "RAYON_NUM_THREADS")


def load(folder):
    """The array, the sidecar and the truth (channels x coils, V/A) of the recording in ``folder``."""
    data = np.load(folder / "windows.npy")
    side = json.loads((folder / "windows.json").read_text())
    lines = (folder / "windows_truth.tsv").read_text().splitlines()
    coils = lines[0].split("\t")[1:]
    truth = np.array([[float(v) for v in ln.split("\t")[1:]] for ln in lines[1:]])
    return data, side, coils, truth


def coil_table(side, coils):
    """Per coil: its frequency and drive amplitude (A), from the schedule's first window."""
    first = {}
    for e in side["excitations"]:
        first.setdefault(e["name"].split("@")[0], e)
    return [(first[c]["frequency"], first[c]["amplitude"]) for c in coils]


def mne_raw(data, side, coils):
    """The recording as an MNE Raw of magnetometers with the coils in ``info["hpi_meas"]``."""
    import mne

    n = len(side["channels"])
    info = mne.create_info(side["channels"], side["sampling_frequency"], "mag")
    # Channels on the upper half of a 10 cm sphere (a Fibonacci lattice), each reading its radial field.
    k = np.arange(n) + 0.5
    z = 1.0 - k / n
    phi = np.pi * (1.0 + 5 ** 0.5) * k
    ez = np.stack([np.sqrt(1 - z * z) * np.cos(phi), np.sqrt(1 - z * z) * np.sin(phi), z], axis=1)
    for ch, n_ in zip(info["chs"], ez):
        ex = np.cross([0.0, 0.0, 1.0], n_)
        ex = ex / np.linalg.norm(ex) if np.linalg.norm(ex) > 1e-9 else np.array([1.0, 0.0, 0.0])
        ch["loc"][:3] = 0.1 * n_
        ch["loc"][3:6] = ex
        ch["loc"][6:9] = np.cross(n_, ex)
        ch["loc"][9:12] = n_
    with info._unlock():
        info["line_freq"] = 50.0
        info["hpi_meas"] = [dict(hpi_coils=[dict(number=i + 1, coil_freq=f)
                                            for i, (f, _) in enumerate(coil_table(side, coils))])]
    return mne.io.RawArray(data, info, verbose="error")


def mne_worker(folder, repeats):
    """MNE's amplitudes (windows x coils x channels, data units) and its times (s); P."""
    import mne
    from mne.chpi import _setup_hpi_amplitude_fitting

    data, side, coils, _ = load(folder)
    raw = mne_raw(data, side, coils)

    def fit():
        return mne.chpi.compute_chpi_amplitudes(raw, t_step_min=WINDOW, t_window=WINDOW,
                                                verbose="error")

    fit()  # numba's compilation
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        amps = fit()
        times.append(time.perf_counter() - t)
    proj = _setup_hpi_amplitude_fitting(raw.info, WINDOW, verbose="error")["proj_op"]
    return times, {"slopes": amps["slopes"], "proj": proj}


def coilcal_worker(folder, repeats, harmonics):
    """coilcal's responses (channels x excitations, V/A) and its times (s)."""
    import coilcal

    data, side, _, _ = load(folder)
    schedule = side["excitations"]

    def fit():
        return coilcal.lockin(data, side["sampling_frequency"], schedule, side["channels"],
                              harmonics=harmonics, verbose=False)

    fit()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        r = fit()
        times.append(time.perf_counter() - t)
    return times, {"values": np.asarray(r.values), "excitations": list(r.excitations)}


def cli_times(folder, binary, repeats, env):
    """Wall times (s) of ``coilcal lockin`` on the recording, writing to a scratch folder."""
    out = Path(tempfile.mkdtemp(prefix="mne-chpi-cli-"))
    cmd = [str(binary), "lockin", str(folder / "windows.npy"), "-o", str(out / "responses.tsv")]
    times = []
    try:
        for i in range(repeats + 1):
            t = time.perf_counter()
            subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, env=env)
            if i:  # the first run warms the page cache
                times.append(time.perf_counter() - t)
    finally:
        shutil.rmtree(out, ignore_errors=True)
    return times


def spawn(args, worker, threads, extra=()):
    """Runs a worker in a fresh process with ``threads`` (None: the default); its times and arrays."""
    env = dict(os.environ)
    for v in THREAD_VARS:
        env.pop(v, None)
        if threads is not None:
            env[v] = str(threads)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(args.package), env.get("PYTHONPATH")]))
    with tempfile.TemporaryDirectory() as tmp:
        save = Path(tmp) / "out.npz"
        subprocess.run([sys.executable, __file__, str(args.folder), "--worker", worker,
                        "--repeats", str(args.repeats), "--save", str(save), *extra],
                       check=True, env=env)
        z = np.load(save, allow_pickle=True)
        return list(z["times"]), {k: z[k] for k in z.files if k != "times"}


def package(extension):
    """A folder with the ``coilcal`` package: python/coilcal beside the built extension."""
    pkg = Path(tempfile.mkdtemp(prefix="mne-chpi-pkg-"))
    shutil.copytree(ROOT / "python" / "coilcal", pkg / "coilcal",
                    ignore=shutil.ignore_patterns("*.so"))
    shutil.copy(extension, pkg / "coilcal" / "_coilcal.abi3.so")
    return pkg


def coilcal_windows(values, excitations, coils):
    """coilcal's responses as windows x coils x channels (V/A)."""
    col = {e: j for j, e in enumerate(excitations)}
    n = sum(1 for e in excitations if e.startswith(coils[0] + "@"))
    out = np.empty((n, len(coils), values.shape[0]))
    for ci, c in enumerate(coils):
        for k in range(n):
            out[k, ci] = values[:, col[f"{c}@{k}"]]
    return out


def rel_rms(x, ref):
    return float(np.sqrt(np.sum((x - ref) ** 2) / np.sum(ref ** 2)))


def accuracy(folder, mne_out, ours):
    """Relative RMS errors against the truth: MNE and coilcal against P·truth, coilcal against truth."""
    _, side, coils, truth = load(folder)
    amp = np.array([a for _, a in coil_table(side, coils)])
    proj = mne_out["proj"]
    truth_p = (proj @ truth).T  # coils x channels, V/A
    slopes = mne_out["slopes"] / amp[None, :, None]  # windows x coils x channels, V/A
    sign = np.sign(np.einsum("wcn,cn->wc", slopes, truth_p))
    slopes *= sign[:, :, None]
    rows = {"MNE (projected)": rel_rms(slopes, np.broadcast_to(truth_p, slopes.shape))}
    for name, out in ours.items():
        win = coilcal_windows(out["values"], list(out["excitations"]), coils)
        projected = np.einsum("mn,wcn->wcm", proj, win)
        rows[f"{name} (projected)"] = rel_rms(projected, np.broadcast_to(truth_p, projected.shape))
        rows[name] = rel_rms(win, np.broadcast_to(truth.T, win.shape))
    return rows


def summary(times):
    return statistics.median(times), min(times), max(times)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("folder", type=Path, help="where lockin_data wrote windows.npy, .json, _truth.tsv")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--coilcal", type=Path, default=ROOT / "target/release/coilcal",
                    help="the coilcal binary (release build)")
    ap.add_argument("--extension", type=Path, default=ROOT / "target/release/lib_coilcal.so",
                    help="the Python extension cargo built (release)")
    ap.add_argument("--worker", choices=["mne", "coilcal", "coilcal6"], help=argparse.SUPPRESS)
    ap.add_argument("--save", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        if args.worker == "mne":
            times, arrays = mne_worker(args.folder, args.repeats)
        else:
            times, arrays = coilcal_worker(args.folder, args.repeats,
                                           6 if args.worker == "coilcal6" else 3)
        np.savez(args.save, times=np.array(times), **arrays)
        return
    args.package = package(args.extension)
    results, outputs = {}, {}
    try:
        for threads, tag in ((1, "1 thread"), (None, "default threads")):
            for worker, name in (("mne", "MNE compute_chpi_amplitudes"),
                                 ("coilcal", "coilcal.lockin"),
                                 ("coilcal6", "coilcal.lockin harmonics=6")):
                t, out = spawn(args, worker, threads)
                results[f"{name}, {tag}"] = summary(t)
                outputs.setdefault(worker, out)
            env = {k: v for k, v in os.environ.items() if k not in THREAD_VARS}
            if threads is not None:
                env["RAYON_NUM_THREADS"] = str(threads)
            results[f"coilcal lockin (CLI, whole process), {tag}"] = summary(
                cli_times(args.folder, args.coilcal, args.repeats, env))
    finally:
        shutil.rmtree(args.package, ignore_errors=True)
    print(f"{'':58s} {'median':>9s} {'min':>9s} {'max':>9s}  (ms, {args.repeats} runs)")
    for k, (med, lo, hi) in results.items():
        print(f"{k:58s} {1e3 * med:9.1f} {1e3 * lo:9.1f} {1e3 * hi:9.1f}")
    for tag in ("1 thread", "default threads"):
        mne_t = results[f"MNE compute_chpi_amplitudes, {tag}"][0]
        lib = results[f"coilcal.lockin, {tag}"][0]
        cli = results[f"coilcal lockin (CLI, whole process), {tag}"][0]
        print(f"{tag}: MNE / coilcal.lockin {mne_t / lib:.2f}, MNE / coilcal.lockin harmonics=6 "
              f"{mne_t / results[f'coilcal.lockin harmonics=6, {tag}'][0]:.2f}, "
              f"CLI / coilcal.lockin {cli / lib:.2f}, MNE / CLI {mne_t / cli:.2f}")
    print("relative RMS error against the simulator's truth (channels x coils x windows):")
    acc = accuracy(args.folder, outputs["mne"],
                   {"coilcal": outputs["coilcal"], "coilcal harmonics=6": outputs["coilcal6"]})
    for k, v in acc.items():
        print(f"  {k:40s} {v:.4e}")


if __name__ == "__main__":
    main()
