"""The demo's sample datasets (``wavetex demo`` runs them through the service).

Samples any fresh machine has: matplotlib's bundled photo, DEM and MRI slice, a synthetic
3D volume, an analytic anisotropic 4D BRDF; and, when ``../shared/data`` is present, one
real dataset of each kind there.
"""

from __future__ import annotations

import gzip
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np

from wavetex.encoder.errors import InputError
from wavetex.encoder.readers import Dataset, read_dataset

DEFAULT_SHARED = Path(__file__).resolve().parents[3] / "shared" / "data"
WARD = "analytic:ward:24"


def _mpl_sample(name: str) -> Path:
    try:
        import matplotlib
    except ImportError:
        raise InputError(
            "the demo's sample data ships with matplotlib: pip install 'wavetex[demo]'"
        ) from None
    return Path(matplotlib.get_data_path()) / "sample_data" / name


def _synthetic_volume(n: int = 96) -> Dataset:
    """A smooth 3D field with a few sharp shells: (n, n, n, 1) uint8."""
    z, y, x = np.meshgrid(*[np.linspace(-1, 1, n)] * 3, indexing="ij")
    r = np.sqrt(x**2 + y**2 + z**2)
    field = 0.5 + 0.3 * np.sin(6 * x) * np.cos(4 * y) + 0.4 * (np.abs(r - 0.6) < 0.04)
    data = np.clip(field * 200, 0, 255).astype(np.uint8)[..., None]
    return Dataset(
        data=data,
        kind="volume",
        name="synthetic-volume",
        axes=("x", "y", "z"),
        channel_names=("density",),
        extra={},
    )


@dataclass(frozen=True)
class Sample:
    """A demo dataset: ``label``, its ``role`` in the demo (photo, dem, mri, volume, brdf,
    ...), a loader, and the file it is read from (None: made in memory)."""

    label: str
    role: str
    load: Callable[[], Dataset]
    path: Path | None = None


def samples(shared: Path | None) -> Iterator[Sample]:
    """The samples; loaders run lazily so one failure names its sample."""
    photo = _mpl_sample("grace_hopper.jpg")
    yield Sample("photo (matplotlib grace_hopper.jpg)", "photo", lambda: read_dataset(photo), photo)

    def dem() -> Dataset:
        elevation = np.load(_mpl_sample("jacksboro_fault_dem.npz"))["elevation"]
        return Dataset(
            data=elevation.astype(np.float32)[..., None],
            kind="image",
            name="jacksboro-dem",
            axes=("y", "x"),
            channel_names=("elevation",),
            extra={},
        )

    def mri() -> Dataset:
        raw = gzip.decompress(_mpl_sample("s1045.ima.gz").read_bytes())
        data = np.frombuffer(raw, np.uint16).reshape(256, 256)[..., None]
        return Dataset(
            data=data.copy(),
            kind="image",
            name="mri-slice",
            axes=("y", "x"),
            channel_names=("intensity",),
            extra={},
        )

    yield Sample("DEM (matplotlib jacksboro_fault_dem.npz)", "dem", dem)
    yield Sample("MRI slice (matplotlib s1045.ima.gz)", "mri", mri)
    yield Sample("volume (synthetic 96^3)", "volume", _synthetic_volume)
    yield Sample("BRDF (analytic anisotropic Ward, 4D)", "brdf", lambda: read_dataset(WARD))
    if shared is None or not shared.is_dir():
        return
    for label, role, rel in [
        ("aerial photo", "photo", "aerial/IMG_2168.JPG"),
        ("HDR photo", "hdr", "hdr/ScanLines_Tree.exr"),
        ("SRTM tile", "dem", "dem/N37W118.hgt"),
        ("MRI volume", "volume", "volume/brainmask.mgz"),
        ("neural MERL BRDF", "merl", "brdf/merl_nbrdf.zip"),
    ]:
        path = shared / rel
        if path.exists():
            yield Sample(f"{label} (shared/data/{rel})", role, partial(read_dataset, path), path)
