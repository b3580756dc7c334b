from typing import Any, Callable, Optional, Union

from . import Calibration

OPM_COIL_TYPE: int

def apply_calibration(
    info: Any, calibration: Calibration, *, rename: Union[dict[str, str], Callable[[str], str], None] = ...,
    nominal_gain: Union[float, dict[str, float], None] = ..., mark_bad: bool = ...,
    verbose: Union[bool, str, int, None] = ...,
) -> Any: ...
