from typing import Any, Callable, Optional, Union

from . import Calibration, Channels

__all__: list[str]

OPM_COIL_TYPE: int

def apply_calibration(
    info: Any, calibration: Calibration, *, rename: Union[dict[str, str], Callable[[str], str], None] = ...,
    nominal_gain: Union[float, dict[str, float], None] = ..., mark_bad: bool = ...,
    channels: Optional[Channels] = ..., verbose: Union[bool, str, int, None] = ...,
) -> Any: ...
def apply_calibration_to_raw(
    raw: Any, calibration: Calibration, nominal_gain: Union[float, dict[str, float]], *, copy: bool = ...,
    rename: Union[dict[str, str], Callable[[str], str], None] = ..., mark_bad: bool = ...,
    channels: Optional[Channels] = ..., verbose: Union[bool, str, int, None] = ...,
) -> Any: ...
