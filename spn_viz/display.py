"""What viser's browser client does to a line's colour, and its inverse, so that a line
shows the colour `spn_viz.look` gives it (the legend's, the plots', rerun's). Boxes lit by
ambient light of intensity pi alone (the debugger's lighting, `debugger.renderer`) show
their colours as lines do, so the same inverse serves them.

viser draws line segments with three.js's `LineMaterial` inside a react-three-fiber canvas,
whose defaults tone-map every tone-mapped material with ACES Filmic (exposure 1) and encode
the result as sRGB; the vertex colours sent are taken as linear. So a colour sent as is
comes out washed: white draws as (226, 226, 226), a red light (235, 45, 45) as (236, 138,
133), both measured in Chromium and both what `shown_rgb` predicts. `line_rgb` sends instead
the colour that shows as the one wanted, or as near as the tone curve allows: its brightest
output is 226 a channel for white, a little more for saturated colours.
"""

from __future__ import annotations

import numpy as np

# three.js's ACESFilmicToneMapping (src/renderers/shaders/ShaderChunk/
# tonemapping_pars_fragment.glsl.js), as row-major matrices acting on column vectors
_IN = np.array(
    [[0.59719, 0.35458, 0.04823], [0.07600, 0.90834, 0.01566], [0.02840, 0.13383, 0.83777]]
)
_OUT = np.array(
    [[1.60475, -0.53108, -0.07367], [-0.10208, 1.10813, -0.00605], [-0.00327, -0.07276, 1.07602]]
)
_IN_INV, _OUT_INV = np.linalg.inv(_IN), np.linalg.inv(_OUT)
_EXPOSURE = 1.0 / 0.6
# RRTAndODTFit(v) = (v (v + A) - B) / (v (C v + D) + E)
_A, _B, _C, _D, _E = 0.0245786, 0.000090537, 0.983729, 0.4329510, 0.238081


def _srgb_decode(c: np.ndarray) -> np.ndarray:
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def _srgb_encode(c: np.ndarray) -> np.ndarray:
    c = np.clip(c, 0.0, 1.0)
    return np.where(c <= 0.0031308, 12.92 * c, 1.055 * c ** (1 / 2.4) - 0.055)


def _fit(v: np.ndarray) -> np.ndarray:
    return (v * (v + _A) - _B) / (v * (_C * v + _D) + _E)


def _fit_inverse(y: np.ndarray) -> np.ndarray:
    """The v >= 0 with `_fit(v) == y` (y below the curve's asymptote 1 / C)."""
    y = np.clip(y, _fit(np.zeros(1))[0], 1 / _C - 1e-6)
    a, b, c = 1 - y * _C, _A - y * _D, -(_B + y * _E)
    return (-b + np.sqrt(b * b - 4 * a * c)) / (2 * a)


def shown_rgb(sent: np.ndarray) -> np.ndarray:
    """(..., 3) uint8: the colour a viser line sent as `sent` shows on screen."""
    x = np.asarray(sent, np.float64) / 255.0 * _EXPOSURE
    y = _fit(x @ _IN.T) @ _OUT.T
    return np.round(255 * _srgb_encode(y)).astype(np.uint8)


def _shown(x: np.ndarray) -> np.ndarray:
    """(n, 3) sent colours in [0, 1] -> (n, 3) shown sRGB in [0, 1], unrounded."""
    return _srgb_encode(_fit(x * _EXPOSURE @ _IN.T) @ _OUT.T)


def _inverse(rgb: np.ndarray, iterations: int = 40) -> np.ndarray:
    """(n, 3) wanted colours -> (n, 3) uint8 colours to send: the exact inverse where it
    lies in [0, 255], else the sendable colour that shows nearest (least squares in sRGB,
    projected Levenberg-Marquardt over the box [0, 1]^3, all colours at once)."""
    want = np.asarray(rgb, np.float64) / 255.0
    y = _srgb_decode(want) @ _OUT_INV.T
    x = np.clip(_fit_inverse(y) @ _IN_INV.T / _EXPOSURE, 0.0, 1.0)
    lam, h = np.full(len(x), 1e-3), 1e-5
    for _ in range(iterations):
        r = _shown(x) - want
        jac = np.stack([(_shown(x + h * e) - _shown(x)) / h for e in np.eye(3)], -1)
        jtj = np.einsum("nki,nkj->nij", jac, jac) + lam[:, None, None] * np.eye(3)
        step = np.linalg.solve(jtj, -np.einsum("nki,nk->ni", jac, r)[..., None])[..., 0]
        cand = np.clip(x + step, 0.0, 1.0)
        better = np.square(_shown(cand) - want).sum(-1) < np.square(r).sum(-1)
        x = np.where(better[:, None], cand, x)
        lam = np.where(better, lam * 0.3, lam * 10.0)
    return np.round(255 * x).astype(np.uint8)


_LUT: dict[int, np.ndarray] = {}  # 24-bit colour -> what to send, filled as colours appear


def line_rgb(rgb: np.ndarray) -> np.ndarray:
    """(..., 3) uint8: what to send to a viser line so that it shows `rgb` (or the nearest
    colour the tone curve can show)."""
    rgb = np.asarray(rgb, np.uint8)
    if rgb.size == 0:
        return rgb.copy()
    if rgb.size <= 48:  # a few colours (roles, lights): look each up, no sort
        out = np.empty_like(rgb)
        flat, dst = rgb.reshape(-1, 3), out.reshape(-1, 3)
        for i, (r, g, b) in enumerate(flat.tolist()):
            k = (r << 16) | (g << 8) | b
            if k not in _LUT:
                _LUT[k] = _inverse(np.array([[r, g, b]], np.uint8))[0]
            dst[i] = _LUT[k]
        return out
    flat = rgb.reshape(-1, 3).astype(np.int64)
    keys = (flat[:, 0] << 16) | (flat[:, 1] << 8) | flat[:, 2]
    uniq, inv = np.unique(keys, return_inverse=True)
    missing = [k for k in uniq.tolist() if k not in _LUT]
    if missing:
        m = np.array(missing, np.int64)
        for k, o in zip(missing, _inverse(np.stack([m >> 16, (m >> 8) & 255, m & 255], -1))):
            _LUT[k] = o
    mapped = np.stack([_LUT[k] for k in uniq.tolist()])
    return mapped[inv.reshape(-1)].reshape(rgb.shape)
