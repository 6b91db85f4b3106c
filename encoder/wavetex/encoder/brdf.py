"""BRDF tables: Rusinkiewicz half/difference coordinates, grids, analytic and neural BRDFs.

Direction convention (Rusinkiewicz 1998): local shading frame with z = surface normal, x = the
tangent of anisotropy. Directions are unit vectors pointing away from the surface, shape (..., 3).

* h = normalize(wi + wo); (theta_h, phi_h) are the spherical angles of h.
* d = Ry(-theta_h) Rz(-phi_h) wi; (theta_d, phi_d) are the spherical angles of d.
* Inverse: wi = Rz(phi_h) Ry(theta_h) d, wo = 2 (wi . h) h - wi.

Grids use cell-start sampling like MERL: sample i of an axis of size N sits at the angle of
fractional index t = i, where

* "square" spacing: angle(t) = (t / N)^2 * max  (theta_h; denser near the specular peak),
* "uniform" spacing: angle(t) = t / N * max.

A table's axis description (``extra["brdf"]["axes"]``, made by :func:`axis_info`) holds name,
size, spacing, max and periodic. Texture coordinates are u = (t + 0.5) / N, so texel centres
coincide with the samples and GL linear filtering interpolates between them; periodic axes
(max = one full period) wrap to [0, 1), the others clamp t to [0, N - 1].
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, TypedDict

import numpy as np
from numpy.typing import ArrayLike, NDArray

BrdfFunction = Callable[[NDArray, NDArray], NDArray]
Weights = Sequence[tuple[NDArray, NDArray]]

UNITS = "BRDF value (1/sr), linear RGB; multiply by cos(theta_i) for reflected radiance"
DIRECTIONS = (
    "z = normal, x = tangent; h = normalize(wi + wo); d = Ry(-theta_h) Rz(-phi_h) wi; "
    "theta/phi are the polar/azimuthal angles of h and d"
)
HORIZON = 1e-6  # cos(theta) at or below this counts as below the horizon (value 0)
RGB = tuple[float, float, float]


class WardParameters(TypedDict):
    alpha_x: float
    alpha_y: float
    rho_d: RGB
    rho_s: RGB


class BlinnParameters(TypedDict):
    exponent: float
    rho_d: RGB
    rho_s: RGB


WARD: WardParameters = {
    "alpha_x": 0.08, "alpha_y": 0.32, "rho_d": (0.1, 0.08, 0.05), "rho_s": (0.2, 0.2, 0.2)
}  # fmt: skip
NEURAL_CHUNK = 1 << 15  # rows per evaluation step; keeps the hidden activations in cache
BLINN: BlinnParameters = {"exponent": 64.0, "rho_d": (0.05, 0.1, 0.3), "rho_s": (0.5, 0.5, 0.5)}


def _rot_z(v: NDArray, angle: NDArray) -> NDArray:
    c, s = np.cos(angle), np.sin(angle)
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    return np.stack(np.broadcast_arrays(c * x - s * y, s * x + c * y, z), axis=-1)


def _rot_y(v: NDArray, angle: NDArray) -> NDArray:
    c, s = np.cos(angle), np.sin(angle)
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    return np.stack(np.broadcast_arrays(c * x + s * z, y, c * z - s * x), axis=-1)


def _spherical(theta: ArrayLike, phi: ArrayLike) -> NDArray:
    theta, phi = np.broadcast_arrays(np.asarray(theta, float), np.asarray(phi, float))
    st = np.sin(theta)
    return np.stack([st * np.cos(phi), st * np.sin(phi), np.cos(theta)], axis=-1)


def half_diff_to_dirs(
    theta_h: ArrayLike, phi_h: ArrayLike, theta_d: ArrayLike, phi_d: ArrayLike
) -> tuple[NDArray, NDArray]:
    """Map broadcastable Rusinkiewicz angles (radians) to (wi, wo), each float64 (..., 3)."""
    theta_h, phi_h = np.asarray(theta_h, float), np.asarray(phi_h, float)
    wi = _rot_z(_rot_y(_spherical(theta_d, phi_d), theta_h), phi_h)
    h = _spherical(theta_h, phi_h)
    wo = 2.0 * np.sum(wi * h, axis=-1, keepdims=True) * h - wi
    return wi, wo


def dirs_to_half_diff(wi: ArrayLike, wo: ArrayLike) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    """Map directions wi, wo (..., 3) to (theta_h, phi_h, theta_d, phi_d), float64 (...).

    Inputs are normalised first; theta in [0, pi], phi in (-pi, pi] (``arctan2``); h is
    undefined for wi = -wo.
    """
    vi, vo = (np.asarray(v, np.float64) for v in (wi, wo))
    vi, vo = (v / np.linalg.norm(v, axis=-1, keepdims=True) for v in (vi, vo))
    h = vi + vo
    h = h / np.linalg.norm(h, axis=-1, keepdims=True)
    theta_h = np.arccos(np.clip(h[..., 2], -1.0, 1.0))
    phi_h = np.arctan2(h[..., 1], h[..., 0])
    d = _rot_y(_rot_z(vi, -phi_h), -theta_h)
    theta_d = np.arccos(np.clip(d[..., 2], -1.0, 1.0))
    phi_d = np.arctan2(d[..., 1], d[..., 0])
    return theta_h, phi_h, theta_d, phi_d


def axis_info(name: str, size: int, spacing: str, max_angle: float, periodic: bool) -> dict:
    """Describe one grid axis (JSON-serialisable); see the module docstring for the mapping."""
    formula = f"(i/{size})^2" if spacing == "square" else f"i/{size}"
    return {
        "name": name,
        "size": size,
        "spacing": spacing,
        "max": max_angle,
        "periodic": periodic,
        "index_to_angle": f"{formula} * {max_angle / np.pi:g}*pi",
    }


def axis_angles(axis: dict) -> NDArray:
    """Sample angles (float64, (size,)) of an axis described by :func:`axis_info`."""
    t = np.arange(axis["size"]) / axis["size"]
    return (t * t if axis["spacing"] == "square" else t) * axis["max"]


def _table_info(parameterization: str, axes: list[dict]) -> dict:
    return {
        "parameterization": parameterization,
        "axes": axes,
        "sampling": "cell-start",
        "texture_coord": "u = (t + 0.5) / size; periodic axes wrap, others clamp t to [0, size-1]",
        "directions": DIRECTIONS,
        "below_horizon": f"0 where cos(theta_i) or cos(theta_o) <= {HORIZON:g}",
        "channels": ["R", "G", "B"],
        "units": UNITS,
    }


def isotropic_info(n_theta_h: int = 90, n_theta_d: int = 90, n_phi_d: int = 180) -> dict:
    """``extra["brdf"]`` for a MERL-style table (theta_h, theta_d, phi_d, RGB).

    theta_h: i -> (i/n)^2 * pi/2; theta_d: j -> j/n * pi/2; phi_d: k -> k/n * pi, periodic
    with period pi (isotropy + reciprocity give f(phi_d) = f(phi_d + pi)).
    """
    axes = [
        axis_info("theta_h", n_theta_h, "square", np.pi / 2, False),
        axis_info("theta_d", n_theta_d, "uniform", np.pi / 2, False),
        axis_info("phi_d", n_phi_d, "uniform", np.pi, True),
    ]
    return _table_info("rusinkiewicz-isotropic", axes)


def anisotropic_info(res: int) -> dict:
    """``extra["brdf"]`` for a 4D table (theta_h, phi_h, theta_d, phi_d, RGB), RES per axis.

    theta_h: i -> (i/RES)^2 * pi/2; phi_h: k -> k/RES * 2pi; theta_d: j -> j/RES * pi/2;
    phi_d: l -> l/RES * 2pi. Both phi axes cover the full period (no symmetry assumed).
    """
    axes = [
        axis_info("theta_h", res, "square", np.pi / 2, False),
        axis_info("phi_h", res, "uniform", 2 * np.pi, True),
        axis_info("theta_d", res, "uniform", np.pi / 2, False),
        axis_info("phi_d", res, "uniform", 2 * np.pi, True),
    ]
    return _table_info("rusinkiewicz", axes)


def merl_grid_angles(
    n_theta_h: int = 90, n_theta_d: int = 90, n_phi_d: int = 180
) -> tuple[NDArray, NDArray, NDArray]:
    """The MERL sample angles (theta_h, theta_d, phi_d) as 1-D float64 arrays (radians)."""
    info = isotropic_info(n_theta_h, n_theta_d, n_phi_d)
    theta_h, theta_d, phi_d = (axis_angles(a) for a in info["axes"])
    return theta_h, theta_d, phi_d


def brdf_coords(kind_info: dict[str, Any], wi: ArrayLike, wo: ArrayLike) -> NDArray:
    """Normalised texture coordinates (..., n_axes) in [0, 1] of directions wi, wo (..., 3).

    ``kind_info`` is a table's ``extra["brdf"]``; axes are returned in table order (phi_h is
    not an axis of isotropic tables). u = (t + 0.5) / size with t the fractional sample index
    of the angle, so a sample direction lands on its texel centre.
    """
    theta_h, phi_h, theta_d, phi_d = dirs_to_half_diff(wi, wo)
    angles = {"theta_h": theta_h, "phi_h": phi_h, "theta_d": theta_d, "phi_d": phi_d}
    coords = []
    for axis in kind_info["axes"]:
        n, x = axis["size"], angles[axis["name"]] / axis["max"]
        if axis["periodic"]:
            coords.append(np.mod((np.mod(x, 1.0) * n + 0.5) / n, 1.0))
        else:
            t = n * (np.sqrt(np.clip(x, 0.0, None)) if axis["spacing"] == "square" else x)
            coords.append((np.clip(t, 0.0, n - 1) + 0.5) / n)
    return np.stack(coords, axis=-1)


def grid_directions(info: dict) -> tuple[dict[str, NDArray], NDArray, NDArray, NDArray]:
    """Directions of the grid of ``info``: (angles, wi, wo, above).

    angles maps axis names to sparse broadcastable sample angles; wi, wo are float64
    (*sizes, 3) (phi_h = 0 for isotropic tables); above is the bool (*sizes) mask of samples
    with wi.z and wo.z > HORIZON.
    """
    names = [a["name"] for a in info["axes"]]
    mesh = np.meshgrid(*(axis_angles(a) for a in info["axes"]), indexing="ij", sparse=True)
    angles = dict(zip(names, mesh, strict=True))
    wi, wo = half_diff_to_dirs(
        angles["theta_h"], angles.get("phi_h", 0.0), angles["theta_d"], angles["phi_d"]
    )
    return angles, wi, wo, (wi[..., 2] > HORIZON) & (wo[..., 2] > HORIZON)


def tabulate_brdf(fn: BrdfFunction, info: dict) -> NDArray:
    """Evaluate ``fn(wi, wo) -> (..., 3)`` on the grid of ``info``; float32 (*sizes, 3).

    Samples at or below the horizon get 0.
    """
    _, wi, wo, above = grid_directions(info)
    with np.errstate(all="ignore"):  # below-horizon garbage is discarded
        values = fn(wi, wo)
    return np.where(above[..., None], values, 0.0).astype(np.float32)


def ward_brdf(
    wi: NDArray,
    wo: NDArray,
    alpha_x: float = WARD["alpha_x"],
    alpha_y: float = WARD["alpha_y"],
    rho_d: Sequence[float] = WARD["rho_d"],
    rho_s: Sequence[float] = WARD["rho_s"],
) -> NDArray:
    """Anisotropic Ward BRDF (float64 (..., 3)) for directions above the horizon.

    f = rho_d/pi + rho_s exp(-tan^2(theta_h) (cos^2 phi_h/ax^2 + sin^2 phi_h/ay^2))
        / (4 pi ax ay sqrt(cos_i cos_o)); symmetric in wi, wo (reciprocal).
    """
    h = wi + wo
    h = h / np.linalg.norm(h, axis=-1, keepdims=True)
    hx, hy, hz = h[..., 0] / alpha_x, h[..., 1] / alpha_y, h[..., 2]
    spec = np.exp(-(hx * hx + hy * hy) / (hz * hz)) / (
        4 * np.pi * alpha_x * alpha_y * np.sqrt(wi[..., 2] * wo[..., 2])
    )
    return np.asarray(rho_d) / np.pi + np.asarray(rho_s) * spec[..., None]


def blinn_brdf(
    wi: NDArray,
    wo: NDArray,
    exponent: float = BLINN["exponent"],
    rho_d: Sequence[float] = BLINN["rho_d"],
    rho_s: Sequence[float] = BLINN["rho_s"],
) -> NDArray:
    """Energy-normalised isotropic Blinn-Phong BRDF (float64 (..., 3)).

    f = rho_d/pi + rho_s (n + 8)/(8 pi) cos^n(theta_h).
    """
    h = wi + wo
    cos_h = h[..., 2] / np.linalg.norm(h, axis=-1)
    spec = (exponent + 8) / (8 * np.pi) * cos_h**exponent
    return np.asarray(rho_d) / np.pi + np.asarray(rho_s) * spec[..., None]


def eval_neural_brdf(
    weights: Weights, theta_h: ArrayLike, theta_d: ArrayLike, phi_d: ArrayLike
) -> NDArray:
    """Evaluate a Neural-BRDF MLP (Sztrajman et al. 2021) at broadcastable angles (radians).

    ``weights`` is [(kernel (in, out), bias (out,)), ...]: 6 -> 21 -> 21 -> 3. Input
    x = (sin theta_h, 0, cos theta_h, d.x, d.y, d.z) with d = (sin theta_d cos phi_d,
    sin theta_d sin phi_d, cos theta_d); hidden layers ReLU; output max(exp(a3 + b3) - 1, 0),
    the BRDF value. Returns float32 (..., 3).
    """
    theta_h = np.asarray(theta_h, float)
    h = np.stack([np.sin(theta_h), np.zeros_like(theta_h), np.cos(theta_h)], axis=-1)
    d = _spherical(theta_d, phi_d)
    (kernel, bias), *rest = weights
    # x @ kernel splits into a half- and a difference-vector part, each on its own (small) grid
    a = h.astype(np.float32) @ kernel[:3] + (d.astype(np.float32) @ kernel[3:] + bias)
    shape = a.shape[:-1]
    a = a.reshape(-1, a.shape[-1])
    rgb = np.empty((len(a), rest[-1][0].shape[1]), np.float32)
    for start in range(0, len(a), NEURAL_CHUNK):
        x = np.maximum(a[start : start + NEURAL_CHUNK], 0.0)
        for kernel, bias in rest[:-1]:
            x = np.maximum(x @ kernel + bias, 0.0)
        kernel, bias = rest[-1]
        rgb[start : start + NEURAL_CHUNK] = np.maximum(np.exp(x @ kernel + bias) - 1.0, 0.0)
    return rgb.reshape(*shape, rgb.shape[-1])


def tabulate_neural_brdf(weights: Weights) -> NDArray:
    """A neural BRDF on the MERL grid: float32 (90, 90, 180, 3), 0 at or below the horizon."""
    angles, _, _, above = grid_directions(isotropic_info())
    with np.errstate(over="ignore"):  # the fit is unconstrained below the horizon
        rgb = eval_neural_brdf(weights, angles["theta_h"], angles["theta_d"], angles["phi_d"])
    return np.where(above[..., None], rgb, np.float32(0))
