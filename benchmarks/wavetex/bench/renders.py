"""Regenerate the example renders in docs/images from the real data in ../shared/data.

    .venv/bin/python -m wavetex.bench.renders [--data DIR] [--out DIR] [--size 640x480]

Encodes the containers it needs into a temporary folder (default options: target PSNR
40 dB), renders each scene of :mod:`wavetex.client.scenes` and writes ``<name>.png`` and
``renders.json`` (the render statistics, encode seconds, the GL renderer) to ``--out``:

- ``terrain.png``: aerial photo IMG_2168.JPG draped over the SRTM tile N36W117 (Death
  Valley; its northern 4:3 window, the photo's aspect), elevation exaggerated;
- ``volume.png``: the skull-stripped MRI brainmask.mgz, 128 view-aligned slices;
- ``brdf_gold-metallic-paint.png``: the neural MERL fit of gold-metallic-paint
  (isotropic 3D table); ``brdf_ward.png``: the analytic anisotropic Ward BRDF (4D table).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import OpenImageIO as oiio

from wavetex.bench import probe
from wavetex.bench.datasets import DEFAULT_DATA
from wavetex.client.context import HeadlessContext
from wavetex.encoder.container import Container
from wavetex.encoder.encoding import EncodeOptions, encode
from wavetex.encoder.readers import read_dataset

ROOT = probe.CHECKOUT


def encode_file(source: str, out: Path, **options: Any) -> tuple[Container, float]:
    """Encode ``source`` (a read_dataset argument) to ``out``: the container, seconds."""
    started = time.perf_counter()
    d = read_dataset(source)
    meta: dict[str, Any] = {
        "kind": d.kind,
        "name": d.name,
        "axes": d.axes,
        "channel_names": d.channel_names,
    }
    encode(d.data, EncodeOptions(**options), **meta, extra=d.extra).write(str(out))
    return Container.open(out), time.perf_counter() - started


def jobs(data: Path, dem: Path) -> list[tuple[str, str, str, dict[str, Any], dict[str, Any]]]:
    """(name, scene, source, encode options, scene args) of each render. The BRDFs' peaks
    dominate their PSNR, so they are encoded closer (the default 40 dB blurs the lobes)."""
    return [
        ("terrain", "terrain", str(data / "aerial" / "IMG_2168.JPG"), {}, {"dem": dem}),
        ("volume", "volume", str(data / "volume" / "brainmask.mgz"), {}, {}),
        ("brdf_gold-metallic-paint", "brdf",
         f"{data / 'brdf' / 'merl_nbrdf.zip'}#gold-metallic-paint", {"target_psnr": 60}, {}),
        ("brdf_ward", "brdf", "analytic:ward", {"target_ratio": 8}, {}),
    ]  # fmt: skip


def write_png(path: Path, image: np.ndarray) -> None:
    """``image`` (H, W, 4) uint8, row 0 = top, as a PNG (OpenImageIO)."""
    height, width, channels = image.shape
    out = oiio.ImageOutput.create(str(path))
    if out is None or not out.open(str(path), oiio.ImageSpec(width, height, channels, "uint8")):
        raise OSError(f"{path}: cannot write ({oiio.geterror()})")
    out.write_image(np.ascontiguousarray(image))
    out.close()


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, default=DEFAULT_DATA)
    p.add_argument("--out", type=Path, default=ROOT / "docs" / "images")
    p.add_argument("--size", default="640x480")
    p.add_argument("--only", nargs="*", help="names of the renders to make (default: all)")
    a = p.parse_args()
    width, height = (int(v) for v in a.size.split("x"))
    a.out.mkdir(parents=True, exist_ok=True)
    with HeadlessContext():
        from OpenGL import GL

        from wavetex.client.scenes import SceneArgs, render

        renderer = GL.glGetString(GL.GL_RENDERER).decode()
        results: dict[str, Any] = {"gl_renderer": renderer, "renders": {}}
        with tempfile.TemporaryDirectory() as tmp:
            dem = Path(tmp) / "dem.npy"
            tile = read_dataset(a.data / "dem" / "N36W117.hgt").data[..., 0]
            np.save(dem, tile[: tile.shape[1] * 3 // 4])
            for name, scene, source, options, extra in jobs(a.data, dem):
                if a.only and name not in a.only:
                    continue
                container, seconds = encode_file(source, Path(tmp) / f"{name}.wct", **options)
                image, stats = render(
                    scene, container, SceneArgs(width=width, height=height, **extra)
                )
                write_png(a.out / f"{name}.png", image)
                stats.update(source=Path(source).name, encode=options, encode_seconds=seconds,
                             ratio=container.manifest.stats.get("ratio"),
                             psnr=container.manifest.stats.get("psnr"))  # fmt: skip
                results["renders"][name] = stats
                print(f"{name}: {stats['ms_per_frame']:.0f} ms/frame, "
                      f"{stats['samples_per_second']:.3g} samples/s", file=sys.stderr)  # fmt: skip
    previous = a.out / "renders.json"
    if a.only and previous.exists():
        old = json.loads(previous.read_text())
        results["renders"] = {**old.get("renders", {}), **results["renders"]}
    previous.write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
