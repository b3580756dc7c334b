"""Type stubs of the coilcal package (docstrings are in the package itself)."""

from dataclasses import dataclass
from os import PathLike
from pathlib import Path
from typing import Any, Callable, Iterator, NamedTuple, Optional, Sequence, Union, overload

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import mne as mne
from ._logging import set_log_level as set_log_level

__version__: str
__all__: list[str]

_Path = Union[str, PathLike[str]]
_Verbose = Union[bool, str, int, None]
F64 = NDArray[np.float64]

@dataclass
class Mapping:
    positions: F64
    directions: F64
    values: F64
    coils: list[str]
    placements: Optional[list[str]] = ...

@dataclass
class Responses:
    channels: list[str]
    excitations: list[str]
    values: F64
    sd: Optional[F64] = ...

@dataclass
class Excitations:
    names: list[str]
    coils: list[str]
    currents: F64

@dataclass
class Channels:
    channels: list[str]
    sensors: list[Optional[str]]
    positions: F64
    orientations: F64
    bad: list[bool]
    sessions: Optional[list[Optional[str]]] = ...

class Model:
    coils: list[str]
    lmax: int
    origin: F64
    reference_radius: float
    coefficients: F64
    nrmse: F64
    cv_nrmse: Optional[F64]
    refinement: Optional[dict[str, Any]]
    def __init__(self, _inner: Any, refinement: Optional[dict[str, Any]] = ...) -> None: ...
    def field(self, points: ArrayLike, currents: Optional[ArrayLike] = ...) -> F64: ...
    def basis(self, points: ArrayLike) -> F64: ...
    def save(self, fname: _Path) -> None: ...
    def to_json(self) -> str: ...
    def __reduce__(self) -> tuple[Callable[..., Model], tuple[str, Optional[dict[str, Any]]]]: ...

@dataclass
class CalibrationChannel:
    channel: str
    sensor: str
    position: F64
    orientation: F64
    gain: float
    sd_pos: float
    sd_angle: float
    sd_gain: float
    rel_residual: float
    status: str
    message: Optional[str] = ...

class Calibration:
    channels: list[str]
    sensors: list[str]
    positions: F64
    orientations: F64
    gains: F64
    sd_pos: F64
    sd_angle: F64
    sd_gain: F64
    rel_residual: F64
    status: list[str]
    messages: list[Optional[str]]
    fit: Optional[dict[str, Any]]
    coil_scales: Optional[dict[str, Any]]
    coil_scales_report: Optional[dict[str, Any]]
    def __init__(
        self, channels: Sequence[str], sensors: Sequence[str], positions: ArrayLike, orientations: ArrayLike,
        gains: ArrayLike, sd_pos: ArrayLike, sd_angle: ArrayLike, sd_gain: ArrayLike, rel_residual: ArrayLike,
        status: Sequence[str], messages: Optional[Sequence[Optional[str]]] = ...,
        fit: Optional[dict[str, Any]] = ..., coil_scales: Optional[dict[str, Any]] = ...,
        coil_scales_report: Optional[dict[str, Any]] = ...,
    ) -> None: ...
    @property
    def ok(self) -> NDArray[np.bool_]: ...
    def __len__(self) -> int: ...
    @overload
    def __getitem__(self, key: Union[str, int]) -> CalibrationChannel: ...
    @overload
    def __getitem__(self, key: Union[slice, ArrayLike, Sequence[str]]) -> Calibration: ...
    def __iter__(self) -> Iterator[CalibrationChannel]: ...
    def __contains__(self, name: object) -> bool: ...
    def to_dataframe(self) -> Any: ...

class Stats(NamedTuple):
    mean: float
    rms: float
    max: float
    count: int

@dataclass
class Comparison:
    names: list[str]
    position: F64
    angle: F64
    gain: F64
    status: list[str]
    position_stats: Stats
    angle_stats: Stats
    gain_stats: Stats
    rotation: F64
    translation: F64
    scale: float
    unmatched: list[str] = ...
    excluded: list[str] = ...
    def __getitem__(self, key: str) -> Any: ...

class Dipoles:
    sources: list[str]
    positions: F64
    moments: F64
    gof: F64
    sd_pos: F64
    status: list[str]
    messages: list[Optional[str]]
    rejected: list[list[str]]
    def __len__(self) -> int: ...

def read_mapping(fname: _Path) -> Mapping: ...
def write_mapping(fname: _Path, mapping: Mapping) -> None: ...
def read_points(fname: _Path) -> F64: ...
def write_channels(fname: _Path, channels: Channels) -> None: ...
def read_responses(fname: _Path) -> Responses: ...
def write_responses(fname: _Path, responses: Responses) -> None: ...
def read_excitations(fname: _Path) -> Excitations: ...
def write_excitations(fname: _Path, excitations: Excitations) -> None: ...
def read_channels(fname: _Path) -> Channels: ...
def read_model(fname: _Path) -> Model: ...
def read_calibration(fname: _Path) -> Calibration: ...
def write_calibration(fname: _Path, calibration: Calibration) -> None: ...
def write_positions(fname: _Path, calibration: Calibration, units: str = ...) -> int: ...
def read_dipoles(fname: _Path) -> Dipoles: ...
def read_recording(fname: _Path) -> dict[str, Any]: ...
def read_schedule(fname: _Path) -> list[dict[str, Any]]: ...
def schedule(
    drives: Union[Sequence[dict], _Path], duration: Optional[float] = ..., *, window: Optional[float] = ...,
    step: Optional[float] = ...,
) -> list[dict[str, Any]]: ...
def basis(points: ArrayLike, lmax: int) -> tuple[F64, list[tuple[int, int]]]: ...
def fit_model(
    positions: Union[ArrayLike, Mapping], directions: Optional[ArrayLike] = ..., values: Optional[ArrayLike] = ...,
    lmax: int = ..., origin: Optional[ArrayLike] = ..., placements: Optional[Sequence[str]] = ..., *,
    coils: Optional[Sequence[str]] = ..., max_model_nrmse: Optional[float] = ..., check_units: bool = ...,
    refine_placements: bool = ..., pose_prior: tuple[float, float] = ..., reference_placement: Optional[str] = ...,
    refine_sensor: bool = ..., sensor_prior: tuple[float, float, float] = ...,
    verbose: _Verbose = ...,
) -> Model: ...
def self_calibrate(
    responses: Responses, references: Calibration, *, channels: Optional[Channels] = ...,
    excitations: Union[Excitations, dict, None] = ..., model: Optional[Model] = ..., lmax: int = ...,
    joint: bool = ..., separate_runs: bool = ..., sessions: bool = ..., common_drift: bool = ...,
    tail_degrees: int = ..., current_sd: Optional[float] = ..., reference_check: Optional[float] = ...,
    check_units: bool = ..., mapping_information: bool = ..., verbose: _Verbose = ...,
) -> SelfCalibration: ...
def track(
    model: Model, calibration: Calibration, recording: dict, *, window: float = ..., step: float = ...,
    update: str = ..., prior: str = ..., process_noise: float = ..., axis_noise: float = ...,
    false_alarm: float = ..., line_frequency: Optional[float] = ..., harmonics: int = ..., rigid: bool = ...,
    frequency_response: Union[_Path, dict, None] = ..., verbose: _Verbose = ...,
) -> Track: ...
def design(
    model: Union[Model, _Path], channels: Union[Channels, Calibration, None] = ..., *, grid: Optional[float] = ...,
    excitations: Union[Excitations, dict, None] = ..., mapping: Union[Mapping, ArrayLike, None] = ...,
    noise: float, peak: float, suggest: bool = ..., candidates: Optional[Model] = ..., verbose: _Verbose = ...,
) -> Design: ...
def design_mapping(
    candidates: Union[Mapping, ArrayLike, None] = ..., *, grid: Optional[float] = ..., radius: Optional[float] = ...,
    centre: Optional[ArrayLike] = ..., lmax: int = ..., count: int, criterion: str = ...,
    origin: Optional[ArrayLike] = ..., verbose: _Verbose = ...,
) -> MappingDesign: ...
def fit_geometry(
    geometry_path: _Path, mapping: Union[Mapping, _Path], *, max_condition: float = ..., fixed_moment: bool = ...,
    check_units: bool = ..., verbose: _Verbose = ...,
) -> GeometryFit: ...
def currents(
    model: Model, components: Optional[str] = ..., peak: float = ..., *, points: Optional[ArrayLike] = ...,
    max_current: Optional[float] = ..., verbose: _Verbose = ...,
) -> Excitations: ...
design_currents = currents
def calibrate(
    model: Model, responses: Union[Responses, ArrayLike], excitations: Union[Excitations, dict, None] = ...,
    sensors: Union[Channels, Sequence[Optional[str]], None] = ..., nominal: Optional[tuple[ArrayLike, ArrayLike]] = ...,
    joint: bool = ..., responses_sd: Optional[ArrayLike] = ..., *, channels: Optional[Sequence[str]] = ...,
    excitation_names: Optional[Sequence[str]] = ..., bad: Optional[Sequence[bool]] = ..., stage: str = ...,
    keep_all_excitations: bool = ..., max_excluded: int = ..., max_model_nrmse: Optional[float] = ...,
    final_fit: str = ..., designed_tilt: str = ..., tilt_gain: bool = ..., coil_scales: bool = ...,
    scale_prior: Optional[float] = ..., designed_scales: str = ..., current_sd: Optional[float] = ...,
    drives: Optional[Sequence[_Path]] = ..., verbose: _Verbose = ...,
) -> Calibration: ...
@dataclass(eq=False, repr=False)
class LockinResponses(Responses):
    in_phase: F64 = ...
    quadrature: F64 = ...
    correlation: F64 = ...
    phase_lag: F64 = ...
    residual_rms: F64 = ...
    phases: Any = ...
    frequency_response: Any = ...
    inconsistent_phase: list[tuple[str, float]] = ...
    drive: list[str] = ...
    window_index: NDArray[np.int64] = ...
    time: F64 = ...
    def window(self, k: int) -> Responses: ...
def lockin(
    data: Any, sfreq: Union[float, Sequence[dict], None] = ..., schedule: Union[Sequence[dict], _Path, None] = ...,
    channels: Optional[Sequence[str]] = ..., *, window: Optional[float] = ..., step: Optional[float] = ...,
    nominal_gain: Optional[float] = ..., line_frequency: Optional[float] = ..., harmonics: int = ..., slope: bool = ...,
    allow_line_collision: bool = ..., min_correlation: Optional[float] = ..., amplitude_slope: str = ...,
    max_phase_spread: float = ..., frequency_response: bool = ..., latency: float = ...,
    reference_frequency: float = ..., verbose: _Verbose = ...,
) -> LockinResponses: ...
def localize(
    calibration: Union[Calibration, Channels], data: ArrayLike, sources: Optional[Sequence[str]] = ..., *,
    gain: Optional[float] = ..., region: Optional[Sequence[float]] = ..., side: str = ..., min_gof: float = ...,
    exclude: Optional[Sequence[str]] = ..., reject_outliers: Optional[float] = ..., verbose: _Verbose = ...,
) -> Dipoles: ...
def compare(
    estimated: Union[Calibration, Channels, Dipoles], reference: Union[Calibration, Channels, Dipoles],
    align: str = ...,
) -> Comparison: ...
def export_fil(
    root: _Path, calibration: Calibration, *, units: str = ..., fiducials: Union[ArrayLike, dict, None] = ...,
    channels: Optional[Channels] = ..., verbose: _Verbose = ...,
) -> ExportReport: ...
def write_fine_calibration(
    fname: _Path, calibration: Calibration, nominal_gain: float, info: Any = ..., *,
    allow_large_factors: bool = ..., verbose: _Verbose = ...,
) -> FineCalibrationReport: ...
def export(
    calibration: Union[Calibration, _Path], *, fil: Optional[_Path] = ..., fine_cal: Optional[_Path] = ...,
    nominal_gain: Optional[float] = ..., units: str = ..., fiducials: Union[ArrayLike, dict, None] = ...,
    channels: Optional[Channels] = ..., info: Any = ..., allow_large_factors: bool = ..., verbose: _Verbose = ...,
) -> tuple[Optional[ExportReport], Optional[FineCalibrationReport]]: ...
@dataclass(frozen=True)
class Simulated:
    folder: Path
    paths: tuple[Path, ...]
    seed: int
def simulate(
    output: _Path, *, preset: str = ..., seed: Optional[int] = ..., config: Optional[_Path] = ...,
    excitations: Optional[_Path] = ..., motion: bool = ..., verbose: _Verbose = ...,
) -> Simulated: ...
def demo(
    output: _Path = ..., *, preset: str = ..., seed: Optional[int] = ..., config: Optional[_Path] = ...,
    refine_placements: bool = ..., refine_sensor: bool = ..., self_calibrate: bool = ...,
) -> Path: ...
from ._results import (
    Design as Design,
    ExportReport as ExportReport,
    FineCalibrationReport as FineCalibrationReport,
    GeometryFit as GeometryFit,
    MappingDesign as MappingDesign,
    SelfCalibration as SelfCalibration,
    SelfCalibrationReport as SelfCalibrationReport,
    Track as Track,
)
