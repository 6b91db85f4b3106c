"""``wavetex render``: draw a container with the GLSL sampler and write the frame.

    wavetex render INPUT.wct [--scene quad|terrain|volume|brdf] -o OUT.png [--float OUT.npy]
        [--width W] [--height H] [--filter nearest|linear] [--level auto|N]
        [--region x0,y0,x1,y1] [--leading u0[,u1]] [--camera SPEC] [--frames N]
        [--gpu-budget MB] [--path x0,y0,x1,y1]

The ``quad`` scene is an orthographic, texel-exact view: pixel ``(x, y)`` samples the pixel
centre of ``region`` (normalized texture coordinates, x = the last array axis; default the
whole dataset) with ``wt_sample_lod``; 3D/4D data at ``--leading`` coordinates of the
leading array axes (default 0.5 each). Without ``--width``/``--height`` the frame has one
texel of the rendered level per pixel (one given: the other keeps texels square).
``--level auto`` renders the finest level the view can show
(:func:`wavetex.client.streaming.quad_level`; without a size: the finest), ``--level N``
level N; either way only the blob prefixes that level needs are uploaded.

The other scenes are ``wavetex.client.scenes.render(scene, container, args)``, imported
only for them; it returns ``(H, W, 4)`` uint8 RGBA (row 0 = top), written as the PNG, and
its statistics (``ms_per_frame``, ``samples_per_second``, ``level``, ``bytes_uploaded``
and ``texture_bytes``: the container's part of it).
``args`` carries ``width``, ``height``, ``filter``, ``camera``, ``frames``, ``dem``, ``slices``,
``window`` and ``exposure`` as given
(None: the scene's default) and ``level`` (None for auto: the finest); its ValueErrors
(a container the scene does not draw, a bad camera) are user errors.

Flags a scene does not use are refused (one line, exit 2), not ignored: ``--region``,
``--leading`` and ``--float`` are for quad; ``--camera`` for the 3D scenes; ``--dem`` for
terrain; ``--slices`` for volume; ``--window LO,HI`` for quad, terrain and volume;
``--exposure`` for every scene.

Output (quad). ``--float``: the float32 readback ``(H, W, C)``, row 0 = the region's lowest
y (array axis 0 ascending), every stored channel (a nodata container's mask last). PNG:
the same rows top to bottom (a 2D image shows as its array does), 8 bits per channel
through :mod:`wavetex.encoder.display` (:func:`quad_pixels`): photos as stored, linear float
images times ``--exposure`` (default: the median luminance at 0.18) through the sRGB
transfer, other data through ``--window`` (default: the encoder's ``stats["window"]``, the
0.5-99.5 percentiles of the valid data), grey for one channel. RGB, or RGBA when the data
has an alpha channel or the view holds nodata samples (alpha 0 there).
It prints the time per frame (quad: median of ``--frames`` finished draws after one
warm-up), samples per second, and the bytes uploaded against a full upload of the container;
``--json`` adds the display mapping used (``display``).

Paged residency (quad). ``--gpu-budget MB`` bounds the GPU textures of the container; when
the level prefix the view needs fits, the render is unpaged as above (small data), else
paged (:mod:`wavetex.client.paging`): each frame is refined (rendered, its missing pages
fetched and loaded, rendered again) until no page is missing, and one line per frame
prints the rounds, the bytes fetched and requests, the bytes of the pages its samples
touched and the bytes resident on the GPU. ``--path x0,y0,x1,y1`` with ``--frames N``
renders a fly-through: N frames zooming from ``--region`` to that region (the region's
size interpolated geometrically, its centre linearly), each at its own level
(``--level auto``) at ``--width`` x ``--height`` (default 512 wide); the PNG and
``--float`` are the last frame (paged without ``--path``: one refined frame, ``--frames``
unused). ``--json`` adds ``frames`` (one object per frame).
The terrain scene takes ``--gpu-budget`` too (:func:`wavetex.client.scenes.render_frames`:
paged when the view's level prefix exceeds it), printing the same line for its frame.
"""

from __future__ import annotations

import argparse
import importlib
import json
import statistics
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from wavetex.client.remote import RemoteContainer
from wavetex.client.streaming import quad_level, texel_size
from wavetex.encoder.cli import (
    PIN_HELP,
    CommandParser,
    close_container,
    open_container,
    run_command,
)
from wavetex.encoder.container import Container, Manifest
from wavetex.encoder.display import (
    Display,
    display_for,
    manifest_nodata,
    parse_exposure,
    parse_window,
    to_pixels,
    valid_samples,
)
from wavetex.encoder.errors import InputError
from wavetex.encoder.output import atomic_write, check_output, write_image
from wavetex.encoder.plan import FULL_REGION, Region, View, full_bytes
from wavetex.encoder.vocabulary import Filter

SCENES = ("quad", "terrain", "volume", "brdf")
MAX_SIZE = 16384


def _budget(text: str | None) -> int | None:
    """``--gpu-budget MB`` in bytes (None: not given)."""
    if text is None:
        return None
    try:
        mb = float(text)
    except ValueError:
        raise InputError(f"--gpu-budget {text!r}: expected a number of MB") from None
    if not 0 < mb <= 1 << 20:
        raise InputError(f"--gpu-budget {text!r}: expected a number of MB in (0, 1048576]")
    return int(mb * (1 << 20))


def zoom_path(start: Region, end: Region, frames: int) -> list[Region]:
    """``frames`` regions from ``start`` to ``end``: the size interpolated geometrically
    (a steady zoom), the centre linearly; the first is ``start``, the last ``end``."""
    out = []
    for i in range(frames):
        f = i / (frames - 1) if frames > 1 else 1.0
        w = (start[2] - start[0]) ** (1 - f) * (end[2] - end[0]) ** f
        h = (start[3] - start[1]) ** (1 - f) * (end[3] - end[1]) ** f
        cx = (1 - f) * (start[0] + start[2]) / 2 + f * (end[0] + end[2]) / 2
        cy = (1 - f) * (start[1] + start[3]) / 2 + f * (end[1] + end[3]) / 2
        x0, y0 = min(max(cx - w / 2, 0.0), 1.0 - w), min(max(cy - h / 2, 0.0), 1.0 - h)
        out.append((x0, y0, x0 + w, y0 + h))
    return out


class Frame(NamedTuple):
    """A rendered frame: ``pixels`` ``(H, W, C)`` uint8 for the PNG (row 0 = top), the
    float32 readback ``(H, W, C)`` (quad only), seconds per frame, samples per second,
    container bytes uploaded, what was drawn (e.g. the level), a note for the summary and
    the display mapping used (JSON)."""

    pixels: NDArray[np.uint8]
    image: NDArray[np.float32] | None
    seconds: float
    samples_per_second: float
    uploaded: int
    what: str
    note: str = ""
    display: dict[str, object] | None = None
    frames: list[dict[str, object]] | None = None  # paged: one record per frame


# the flags only some scenes use (the others: every scene)
SCENE_FLAGS: dict[str, tuple[str, ...]] = {
    "region": ("quad",),
    "leading": ("quad",),
    "float": ("quad",),
    "camera": ("terrain", "volume", "brdf"),
    "dem": ("terrain",),
    "slices": ("volume",),
    "skip": ("volume",),
    "window": ("quad", "terrain", "volume"),
    "gpu_budget": ("quad", "terrain"),
    "path": ("quad",),
}


FLAG_NAMES = {"skip": "no-skip"}  # the flag that sets an argument, where not its name


def check_scene_flags(args: argparse.Namespace) -> None:
    """Refuse a flag given that ``args.scene`` does not use (:data:`SCENE_FLAGS`)."""
    for name, scenes in SCENE_FLAGS.items():
        if getattr(args, name) is None or args.scene in scenes:
            continue
        if name == "camera":
            raise InputError("the quad scene takes --region, not --camera")
        names = scenes[0] if len(scenes) == 1 else f"{', '.join(scenes[:-1])} and {scenes[-1]}"
        flag = FLAG_NAMES.get(name, name.replace("_", "-"))
        plural = "s" if len(scenes) > 1 else ""
        raise InputError(f"--{flag} is for the {names} scene{plural} only")


def _floats(text: str, what: str, count: int) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise InputError(f"{what} {text!r}: expected {count} comma-separated numbers") from None
    if len(values) != count or not all(0.0 <= v <= 1.0 for v in values):
        numbers = "a number" if count == 1 else f"{count} numbers"
        raise InputError(f"{what} {text!r}: expected {numbers} in [0, 1]")
    return values


def _region(text: str | None) -> Region:
    if text is None:
        return FULL_REGION
    x0, y0, x1, y1 = _floats(text, "--region", 4)
    if not (x0 < x1 and y0 < y1):
        raise InputError(f"--region {text!r}: needs x0 < x1 and y0 < y1")
    return x0, y0, x1, y1


def _level(text: str, m: Manifest) -> int | None:
    """None for ``auto``, else the level, checked against ``0..h``."""
    if text == "auto":
        return None
    try:
        level = int(text)
    except ValueError:
        raise InputError(f"--level {text!r}: expected 'auto' or an integer") from None
    if not 0 <= level <= m.levels:
        raise InputError(f"--level {level} outside 0..{m.levels}")
    return level


def _size(
    m: Manifest, args: argparse.Namespace, level: int | None, region: Region
) -> tuple[tuple[int, int], int]:
    """The quad's ``(width, height)`` and level (module docstring)."""
    if args.width is None and args.height is None:
        level = m.levels if level is None else level
        size = texel_size(m, level, region)
    else:
        tx, ty = texel_size(m, m.levels, region)
        if m.dims == 1:
            size = (args.width or tx, args.height or 1)
        else:
            width = args.width or max(1, round(args.height * tx / ty))
            size = (width, args.height or max(1, round(args.width * ty / tx)))
        level = quad_level(m, size, region) if level is None else level
    if max(size) > MAX_SIZE:
        raise InputError(f"a {size[0]}x{size[1]} frame exceeds {MAX_SIZE} pixels a side")
    return size, level


def _render_quad(container: Container, args: argparse.Namespace) -> Frame:
    m = container.manifest
    region, level = _region(args.region), _level(args.level, m)
    leading_count = max(m.dims - 2, 0)
    leading = (0.5,) * leading_count
    if args.leading is not None:
        if not leading_count:
            raise InputError(f"{m.dims}D data takes no --leading coordinates")
        leading = _floats(args.leading, "--leading", leading_count)
    budget = _budget(args.gpu_budget)
    if args.path is not None:
        if budget is None:
            raise InputError("--path needs --gpu-budget (the paged fly-through)")
        path = zoom_path(region, _region(args.path), args.frames)
        if args.width is None and args.height is None:
            args.width = 512
        size, _ = _size(m, args, level, path[-1])
    else:
        size, level = _size(m, args, level, region)
        path = [region]
    if budget is not None:
        from wavetex.client.paging import use_paging

        finest = max(quad_level(m, size, r) if level is None else level for r in path)
        if use_paging(m, finest, budget):
            return _render_paged(container, args, size, level, leading, path, budget)
        if args.path is not None:
            raise InputError(
                f"--path: the level {finest} prefix fits in the budget, so the render is"
                " unpaged; give a smaller --gpu-budget for the paged fly-through"
            )
    assert level is not None
    from wavetex.client.context import GLUnavailable, HeadlessContext

    try:
        context = HeadlessContext()
    except GLUnavailable as exc:
        raise InputError(f"cannot render without OpenGL: {exc}") from None
    try:
        from wavetex.client.quad import QuadRenderer  # loads OpenGL: after the context

        view = View(region, leading)
        filter: Filter = args.filter or "nearest"
        with QuadRenderer(container, filter, max_level=level, view=view) as renderer:
            image = renderer.render(size, level, leading, region)
            seconds = renderer.frame_times(size, args.frames, level, leading, region)
            uploaded = renderer.textures.nbytes
    finally:
        context.close()
    median = statistics.median(seconds)
    pixels, display = quad_pixels(image, m, parse_window(args.window), args.exposure)
    what = f"level {level}/{m.levels} {args.filter or 'nearest'}"
    rate = size[0] * size[1] / median
    return Frame(pixels, image, median, rate, uploaded, what, display=display.record())


def _render_paged(
    container: Container,
    args: argparse.Namespace,
    size: tuple[int, int],
    level: int | None,
    leading: tuple[float, ...],
    path: list[Region],
    budget: int,
) -> Frame:
    """The paged quad: each region of ``path`` refined until it converges (module
    docstring), one line printed per frame; the last frame is the output."""
    import time

    from wavetex.client.context import GLUnavailable, HeadlessContext

    m = container.manifest
    try:
        context = HeadlessContext()
    except GLUnavailable as exc:
        raise InputError(f"cannot render without OpenGL: {exc}") from None
    records: list[dict[str, object]] = []
    try:
        from wavetex.client.quad import QuadRenderer  # loads OpenGL: after the context

        filter: Filter = args.filter or "nearest"
        with QuadRenderer(container, filter, budget=budget) as renderer:
            for i, region in enumerate(path):
                lv = quad_level(m, size, region) if level is None else level
                start = time.perf_counter()
                image, stats = renderer.refine(size, lv, leading, region)
                seconds = time.perf_counter() - start
                record: dict[str, object] = {
                    "frame": i,
                    "region": list(region),
                    "level": lv,
                    "rounds": stats.rounds,
                    "converged": stats.converged,
                    "fetched_bytes": stats.fetched_bytes,
                    "requests": stats.requests,
                    "loaded_bytes": stats.loaded_bytes,
                    "touched_bytes": stats.touched_bytes,
                    "resident_bytes": stats.resident_bytes,
                    "evicted_pages": stats.evicted,
                    "ms": seconds * 1e3,
                    "first_ms": stats.first_ms,
                }
                records.append(record)
                if not args.json:
                    state = "converged" if stats.converged else "NOT converged (budget)"
                    print(
                        f"frame {i}: level {lv}/{m.levels}, {stats.rounds} rounds {state}, "
                        f"fetched {stats.fetched_bytes} bytes in {stats.requests} requests, "
                        f"touched {stats.touched_bytes}, resident {stats.resident_bytes} "
                        f"of {budget} bytes, {seconds * 1e3:.1f} ms (first render "
                        f"{stats.first_ms:.1f} ms)"
                    )
            allocated = renderer.textures.nbytes
    finally:
        context.close()
    pixels, display = quad_pixels(image, m, parse_window(args.window), args.exposure)
    what = f"level {records[-1]['level']}/{m.levels} {filter} paged"
    rate = size[0] * size[1] / max(seconds, 1e-9)
    return Frame(
        pixels, image, seconds, rate, allocated, what, display=display.record(), frames=records
    )


def _render_scene(container: Container, args: argparse.Namespace) -> Frame:
    m = container.manifest
    level = _level(args.level, m)
    try:
        scenes = importlib.import_module("wavetex.client.scenes")
    except Exception as exc:  # a missing package or system library (pyrender, pyglet, GL)
        raise InputError(
            f"scene {args.scene!r} is not available: wavetex.client.scenes does not import"
            f" ({type(exc).__name__}: {exc})"
        ) from None
    keys = ("width", "height", "filter", "camera", "frames", "dem", "slices", "skip", "exposure")
    given = {k: getattr(args, k) for k in keys} | {"window": parse_window(args.window)}
    given["budget"] = _budget(args.gpu_budget)
    try:
        pixels, stats = scenes.render(
            args.scene, container, argparse.Namespace(**given, level=level)
        )
    except ValueError as exc:
        raise InputError(f"scene {args.scene!r}: {exc}") from None
    what = f"level {stats['level']}/{m.levels} {stats.get('filter', '')}".rstrip()
    uploaded = stats.get("texture_bytes", stats["bytes_uploaded"])
    other = stats["bytes_uploaded"] - uploaded
    note = f", +{other} other bytes (meshes)" if other else ""
    seconds = stats["ms_per_frame"] / 1e3
    rate = stats["samples_per_second"]
    frames = None
    if (paging := stats.get("paging")) is not None:  # a paged terrain view (module docstring)
        frames = [{"frame": 0, "level": stats["level"], **paging}]
        if not args.json:
            state = "converged" if paging["converged"] else "NOT converged (budget)"
            print(
                f"frame 0: level {stats['level']}/{m.levels}, {paging['rounds']} rounds {state}, "
                f"fetched {paging['fetched_bytes']} bytes in {paging['requests']} requests, "
                f"touched {paging['touched_bytes']}, resident {paging['resident_bytes']} "
                f"of {given['budget']} bytes (first render {paging['first_ms']:.1f} ms)"
            )
        what += " paged"
    return Frame(pixels, None, seconds, rate, uploaded, what, note, stats.get("display"), frames)


def quad_pixels(
    image: NDArray[np.float32],
    m: Manifest,
    window: tuple[float, float] | None = None,
    exposure: float | None = None,
) -> tuple[NDArray[np.uint8], Display]:
    """The quad's readback ``(H, W, C)`` -> the PNG's ``(H, W, 3 or 4)`` uint8 (the same
    rows: row 0 = array row 0 at the top), through :func:`wavetex.encoder.display.display_for`
    (module docstring), and the mapping used. With nodata, channel C - 1 is the validity
    mask (the sampler leaves it raw: void where < 0.5); NaN samples are void too."""
    has_nodata, _ = manifest_nodata(m)
    data_channels = m.channels - 1 if has_nodata else m.channels
    values = image[..., :data_channels]
    valid = valid_samples(values, None)
    if has_nodata:
        valid &= image[..., data_channels] >= 0.5
    display = display_for(
        m.kind, m.source_dtype, m.stats, window=window, exposure=exposure,
        values=values, valid=valid, transform=m.transform,
    )  # fmt: skip
    rgba = to_pixels(values, display, valid)
    keep_alpha = data_channels == 4 or not valid.all()
    return (rgba if keep_alpha else np.ascontiguousarray(rgba[..., :3])), display


def open_input(text: str, manifest_sha256: str | None = None) -> Container:
    """A local ``.wct`` file, or a dataset on a server (``http(s)://.../v1/datasets/ID``);
    ``manifest_sha256`` pins its manifest."""
    return open_container(text, manifest_sha256)


def render_record(
    args: argparse.Namespace, frame: Frame, container: Container, full: int
) -> dict[str, object]:
    """What ``wavetex render --json`` prints: the summary lines' numbers as one object."""
    height, width = frame.pixels.shape[:2]
    record: dict[str, object] = {
        "output": str(args.output),
        "scene": args.scene,
        "width": int(width),
        "height": int(height),
        "drawn": frame.what,
        "ms_per_frame": frame.seconds * 1e3,
        "samples_per_second": frame.samples_per_second,
        "bytes_uploaded": frame.uploaded,
        "full_bytes": full,
        "display": frame.display,
    }
    if frame.frames is not None:
        record["frames"] = frame.frames
    if isinstance(container, RemoteContainer):
        st = container.stats
        record.update(
            file_bytes=container.file_bytes,
            fetched_bytes=st.fetched_bytes,
            requests=st.requests,
            wire_bytes=st.wire_bytes,
            cached_bytes=st.cached_bytes,
        )
    return record


def render_main(argv: Sequence[str]) -> int:
    """``wavetex render INPUT.wct -o OUT.png [options]`` (module docstring)."""
    p = CommandParser(prog="wavetex render", description="Render a .wct container")
    p.add_argument("input", help="a .wct file, or a dataset URL http://HOST/v1/datasets/ID")
    p.add_argument("--scene", default="quad", help=f"{' | '.join(SCENES)} (default quad)")
    p.add_argument("--manifest-sha256", metavar="HEX", help=PIN_HELP)
    p.add_argument("-o", "--output", required=True, type=Path, help="output .png")
    p.add_argument("--float", type=Path, metavar="OUT.npy", help="also the float32 readback")
    p.add_argument("--width", type=int, help="frame width in pixels (default: one texel per pixel)")
    p.add_argument("--height", type=int, help="frame height (one given: texels stay square)")
    p.add_argument("--filter", choices=["nearest", "linear"], help="default: quad nearest")
    p.add_argument(
        "--level", default="auto", metavar="auto|N", help="level to render (auto: what shows)"
    )
    p.add_argument("--region", metavar="x0,y0,x1,y1", help="quad: normalized, texture order")
    p.add_argument("--leading", metavar="u0[,u1]", help="quad: 3D/4D slice coordinates")
    p.add_argument(
        "--camera",
        metavar="EX,EY,EZ[,TX,TY,TZ]",
        help="3D scenes: the eye position, and the target (default the origin); the object"
        " fits in about [-1, 1]^3, z up",
    )
    p.add_argument("--frames", type=int, default=3, help="timed frames (median)")
    p.add_argument(
        "--dem",
        help="terrain: elevation (SRTM .hgt, .npy, or an image); default: the container"
        " itself when it is elevation data (one channel, not a photo), else matplotlib's DEM",
    )
    p.add_argument("--slices", type=int, help="volume: samples along each ray (default 128)")
    p.add_argument(
        "--no-skip",
        dest="skip",
        action="store_false",
        default=None,
        help="volume: march every sample (no empty-space skipping, no early termination)",
    )
    p.add_argument(
        "--window",
        metavar="LO,HI",
        help="quad, terrain, volume: the data values shown black (volume: transparent) to"
        " white (default: the 0.5-99.5 percentiles of the valid data; --window=-5,5 for a"
        " negative LO)",
    )
    p.add_argument(
        "--exposure",
        type=float,
        help="every scene: linear radiance scale before the sRGB transfer (float images:"
        " default the median luminance at 0.18; brdf: 1)",
    )
    p.add_argument(
        "--gpu-budget",
        metavar="MB",
        help="quad: GPU texture budget; beyond it the render is paged and refined per frame",
    )
    p.add_argument(
        "--path",
        metavar="x0,y0,x1,y1",
        help="quad, with --gpu-budget: a fly-through of --frames N frames from --region to this",
    )
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    args = p.parse_args(argv)

    def body() -> int:
        if args.scene not in SCENES:
            raise InputError(f"unknown scene {args.scene!r} (scenes: {', '.join(SCENES)})")
        if args.frames < 1:
            raise InputError(f"--frames {args.frames} must be >= 1")
        check_scene_flags(args)
        parse_window(args.window)
        parse_exposure(args.exposure)
        for name in ("width", "height"):
            value = getattr(args, name)
            if value is not None and not 1 <= value <= MAX_SIZE:
                raise InputError(f"--{name} {value} outside 1..{MAX_SIZE}")
        check_output(args.output, (".png",))
        if args.float is not None:
            check_output(args.float, (".npy",))
        container = open_input(args.input, args.manifest_sha256)
        m = container.manifest
        render = _render_quad if args.scene == "quad" else _render_scene
        try:
            frame = render(container, args)
        finally:
            close_container(container)
        atomic_write(args.output, lambda tmp: write_image(tmp, frame.pixels))
        if args.float is not None and frame.image is not None:
            image = frame.image
            atomic_write(args.float, lambda tmp: np.save(tmp, image))
        height, width = frame.pixels.shape[:2]
        full, rate = full_bytes(m), frame.samples_per_second / 1e6
        if args.json:
            print(json.dumps(render_record(args, frame, container, full)))
            return 0
        print(
            f"{args.output}: {args.scene} {width}x{height} {frame.what}, "
            f"{frame.seconds * 1e3:.2f} ms/frame, {rate:.2f} M samples/s, "
            f"uploaded {frame.uploaded} of {full} bytes ({100 * frame.uploaded / full:.1f}%)"
            f"{frame.note}"
        )
        if isinstance(container, RemoteContainer):
            st = container.stats
            print(
                f"fetched {st.fetched_bytes} of {container.file_bytes} bytes "
                f"({100 * st.fetched_bytes / max(container.file_bytes, 1):.1f}%) in "
                f"{st.requests} requests ({st.wire_bytes} on the wire), "
                f"{st.cached_bytes} bytes from the cache"
            )
        return 0

    return run_command(body)
