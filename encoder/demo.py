"""``wavetex demo``: encode sample datasets any fresh machine has, and print what it made.

Samples: matplotlib's bundled photo, DEM and MRI slice, a synthetic 3D volume, an analytic
anisotropic 4D BRDF, and, when ``../shared/data`` (or ``--data DIR``) is present, one real
dataset of each kind there. Each is encoded, written, reopened, decoded and checked.
"""

from __future__ import annotations

import argparse
import gzip
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import numpy as np

from wavetex.encoder.cli import run_command
from wavetex.encoder.container import Container
from wavetex.encoder.decoder import decode
from wavetex.encoder.encoding import EncodeOptions, encode_dataset
from wavetex.encoder.errors import InputError
from wavetex.encoder.readers import Dataset, read_dataset

DEFAULT_SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"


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


def samples(shared: Path | None) -> Iterator[tuple[str, Callable[[], Dataset]]]:
    """(label, loader) pairs; loaders run lazily so one failure names its sample."""
    yield (
        "photo (matplotlib grace_hopper.jpg)",
        lambda: read_dataset(_mpl_sample("grace_hopper.jpg")),
    )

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

    yield "DEM (matplotlib jacksboro_fault_dem.npz)", dem
    yield "MRI slice (matplotlib s1045.ima.gz)", mri
    yield "volume (synthetic 96^3)", _synthetic_volume
    yield "BRDF (analytic anisotropic Ward, 4D)", lambda: read_dataset("analytic:ward:24")
    if shared is None or not shared.is_dir():
        return
    for label, rel in [
        ("aerial photo", "aerial/IMG_2168.JPG"),
        ("HDR photo", "hdr/ScanLines_Tree.exr"),
        ("SRTM tile", "dem/N37W118.hgt"),
        ("MRI volume", "volume/brainmask.mgz"),
        ("neural MERL BRDF", "brdf/merl_nbrdf.zip"),
    ]:
        if (shared / rel).exists():
            yield f"{label} (shared/data/{rel})", lambda p=shared / rel: read_dataset(p)


def demo_main(argv: Sequence[str]) -> int:
    p = argparse.ArgumentParser(prog="wavetex demo", description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=Path("out/demo"), help="where the .wct go")
    p.add_argument("--data", type=Path, default=DEFAULT_SHARED, help="shared data folder")
    p.add_argument("--target-psnr", type=float, default=40.0)
    p.add_argument("--quant", choices=["auto", "f32", "f16", "u8"], default="auto")
    args = p.parse_args(argv)

    def body() -> int:
        args.out.mkdir(parents=True, exist_ok=True)
        header = f"{'dataset':48} {'shape':>18} {'ratio':>7} {'PSNR dB':>8} {'bits/t':>7} {'s':>6}"
        print(header)
        print("-" * len(header))
        for label, load in samples(args.data):
            started = time.perf_counter()
            ds = load()
            options = EncodeOptions(target_psnr=args.target_psnr, quant=args.quant)
            enc = encode_dataset(ds, options)
            path = args.out / f"{ds.name.replace(':', '-')}.wct"
            enc.write(str(path))
            c = Container.open(path)
            if decode(c).shape != ds.data.shape:
                raise InputError(f"{path}: decoded shape differs from the source")
            s = c.manifest.stats
            shape = "x".join(map(str, ds.data.shape))
            psnr = "exact" if s["psnr"] is None else f"{s['psnr']:.2f}"
            print(
                f"{label[:48]:48} {shape:>18} {s['ratio']:7.2f} {psnr:>8} "
                f"{s['bits_per_texel']:7.2f} {time.perf_counter() - started:6.2f}"
            )
        print(f"\ncontainers in {args.out}/ (inspect with: wavetex info FILE.wct --json)")
        return 0

    return run_command(body)
