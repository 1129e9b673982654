"""float32 sine and cosine that equal, bit for bit, what Waymo's TensorFlow reference computes.

A 1-ulp difference in a box's sine moves a sample point by ~1e-5 cells, enough to flip a `round` and
change a cell, so "close" is not good enough for grids that must equal the reference. TensorFlow's CPU
kernels evaluate `tf.sin`/`tf.cos` in two ways (measured on TF 2.13 against 2.1M random inputs and 3000
scalar angles: zero mismatches with the functions below):

- tensors of at least one SIMD packet go through Eigen's `psincos_float`, the non-FMA variant (the
  TF wheels are built without FMA): a Cody-Waite range reduction in four steps and two minimax
  polynomials, each multiply and add rounded separately. `eigen_sincos` re-implements it in torch.
- a tensor smaller than one packet (the per-scene SDC angle, shape [1, 1, 1, 1]) goes through the C
  library's `sinf`/`cosf`, which glibc computes with its own algorithm. `libm_sincos` calls it.

Neither is torch's `sin` (SLEEF), nor a correctly rounded sine: each differs from TF in 13-18% of inputs.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import math

import numpy as np
import torch

_TWO_OVER_PI = 0.636619746685028076171875
_ROUNDING_MAGIC = 12582912.0  # 1.5 * 2**23: adding it rounds to an integer kept in the low mantissa bits.
_PI_OVER_2_PARTS = (
    -1.5703125,
    -0.000483989715576171875,
    1.62865035235881805419921875e-07,
    5.5644315544167710640977020375430583953857421875e-11,
)
_COS_POLY = (
    2.4372266125283204019069671630859375e-05,
    -0.00138865201734006404876708984375,
    0.041666619479656219482421875,
    -0.5,
    1.0,
)
_SIN_POLY = (
    -0.0001959234114083702898469196984621021329076029360294342041015625,
    0.0083326873655616851693794799871284340042620897293090820312500000,
    -0.1666666203982298255503735617821803316473960876464843750000000000,
)
# Beyond these, Eigen switches to a slower exact reduction; box yaws never get there.
_EIGEN_HUGE_ARGUMENT = 18838.0


def eigen_sincos(angle: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(sin, cos) of a float32 tensor exactly as Eigen's packet `psincos_float` (non-FMA) computes them.

    Arguments of magnitude >= 18838 rad (never a real heading) fall back to float64 rounded to float32.
    """
    if angle.dtype != torch.float32:
        raise TypeError(f"eigen_sincos expects float32, got {angle.dtype}")

    def const(value: float) -> torch.Tensor:
        return torch.tensor(value, dtype=torch.float32, device=angle.device)

    magnitude = angle.abs()
    shifted = magnitude * const(_TWO_OVER_PI) + const(_ROUNDING_MAGIC)
    quadrant = shifted.view(torch.int32)
    multiple = shifted - const(_ROUNDING_MAGIC)
    reduced = magnitude
    for part in _PI_OVER_2_PARTS:
        reduced = multiple * const(part) + reduced
    squared = reduced * reduced
    cos_poly = const(_COS_POLY[0])
    for coefficient in _COS_POLY[1:]:
        cos_poly = cos_poly * squared + const(coefficient)
    sin_poly = const(_SIN_POLY[0])
    for coefficient in _SIN_POLY[1:]:
        sin_poly = sin_poly * squared + const(coefficient)
    sin_poly = (sin_poly * squared) * reduced + reduced

    even = (quadrant & 1) == 0
    sine = torch.where(even, sin_poly, cos_poly)
    cosine = torch.where(even, cos_poly, sin_poly)
    sine = torch.where(((quadrant & 2) != 0) ^ torch.signbit(angle), -sine, sine)
    cosine = torch.where(((quadrant + 1) & 2) != 0, -cosine, cosine)

    huge = magnitude >= _EIGEN_HUGE_ARGUMENT
    if bool(huge.any()):
        wide = angle.double()
        sine = torch.where(huge, torch.sin(wide).float(), sine)
        cosine = torch.where(huge, torch.cos(wide).float(), cosine)
    return sine, cosine


def _load_libm() -> ctypes.CDLL | None:
    name = ctypes.util.find_library("m")
    try:
        library = ctypes.CDLL(name) if name else None
    except OSError:
        return None
    if library is None:
        return None
    for function in (library.sinf, library.cosf):
        function.restype = ctypes.c_float
        function.argtypes = [ctypes.c_float]
    return library


_LIBM = _load_libm()


def libm_sincos(angles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(sin, cos) of each float32 angle through the C library's `sinf`/`cosf`, as TF's scalar path does.

    Without a loadable libm, falls back to float64 rounded to float32 (differs from glibc in ~1% of
    angles). Meant for a handful of values (one angle per scene): it loops in Python.
    """
    values = np.asarray(angles, dtype=np.float32).reshape(-1)
    if _LIBM is None:
        wide = values.astype(np.float64)
        return np.sin(wide).astype(np.float32), np.cos(wide).astype(np.float32)
    sine = np.array([_LIBM.sinf(float(v)) for v in values], dtype=np.float32)
    cosine = np.array([_LIBM.cosf(float(v)) for v in values], dtype=np.float32)
    return sine, cosine


HALF_PI_FLOAT32 = np.float32(math.pi / 2)
