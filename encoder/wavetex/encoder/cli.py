"""The ``wavetex`` command: a small dispatcher plus the encoder's own subcommands.

Each part of wavetex registers subcommands as entry points in the group
``wavetex.commands`` (``name = "module:function"``, the function taking ``argv`` and
returning an exit status). The dispatcher imports only the one it runs, so the base
never imports the parts built on it.

Exit status: 0 success, 2 a user error (one line on stderr, no traceback), 130 interrupted.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from collections.abc import Callable, Sequence
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any

import numpy as np

from wavetex.encoder.container import new_file_mode
from wavetex.encoder.errors import InputError, WavetexError

GROUP = "wavetex.commands"


def _commands() -> dict[str, Any]:
    return {ep.name: ep for ep in entry_points(group=GROUP)}


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``wavetex``: ``wavetex COMMAND [ARGS...]``."""
    args = list(sys.argv[1:] if argv is None else argv)
    commands = _commands()
    if not args or args[0] in ("-h", "--help"):
        print("usage: wavetex COMMAND [ARGS...]\n\ncommands:\n  " + "\n  ".join(sorted(commands)))
        return 0 if args else 2
    name, rest = args[0], args[1:]
    if name not in commands:
        print(
            f"wavetex: error: unknown command {name!r} (commands: {', '.join(sorted(commands))})",
            file=sys.stderr,
        )
        return 2
    try:
        return int(commands[name].load()(rest) or 0)
    except BrokenPipeError:  # e.g. `wavetex info --json | head`
        sys.stderr.close()
        return 0


def run_command(body: Callable[[], int | None]) -> int:
    """Run a subcommand body, turning user errors into one line on stderr and status 2."""
    try:
        return int(body() or 0)
    except WavetexError as exc:
        print(f"wavetex: error: {exc}", file=sys.stderr)
        return 2
    except MemoryError:
        print(
            "wavetex: error: out of memory (the dataset is too large for this machine)",
            file=sys.stderr,
        )
        return 2
    except KeyboardInterrupt:
        print("wavetex: interrupted", file=sys.stderr)
        return 130


def _base_levels(text: str) -> int | str:
    if text == "auto":
        return text
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected 'auto' or an integer, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError("base levels must be >= 0")
    return value


def _shape(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(v) for v in text.lower().replace("x", ",").split(",") if v)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected a shape like 512,512,140, got {text!r}"
        ) from None


def _progress_bar() -> tuple[Callable[[float, str], None], Callable[[], None]]:
    """A tqdm bar on a terminal, nothing otherwise."""
    if not sys.stderr.isatty():
        return (lambda fraction, stage: None), (lambda: None)
    from tqdm import tqdm

    bar = tqdm(total=100, unit="%", bar_format="{desc:10} {bar} {percentage:3.0f}% {elapsed}")

    def update(fraction: float, stage: str) -> None:
        bar.set_description_str(stage)
        bar.update(max(0, round(100 * fraction) - bar.n))

    return update, bar.close


def _check_output(path: Path, suffixes: tuple[str, ...]) -> None:
    if path.suffix.lower() not in suffixes:
        raise InputError(f"{path}: output must end in one of {', '.join(suffixes)}")
    if not path.parent.resolve().is_dir():
        raise InputError(f"{path}: directory {path.parent} does not exist")


def encode_main(argv: Sequence[str]) -> int:
    """``wavetex encode INPUT -o OUT.wct [options]``."""
    p = argparse.ArgumentParser(prog="wavetex encode", description="Encode a dataset into .wct")
    p.add_argument(
        "input",
        help="image, volume, .npy, raw, MERL .binary, BRDF zip[#NAME], or analytic:NAME[:RES]",
    )
    p.add_argument("-o", "--output", required=True, type=Path, help="output .wct file")
    p.add_argument("--kind", choices=["image", "volume", "brdf", "array"])
    target = p.add_mutually_exclusive_group()
    target.add_argument("--threshold", type=float, help="drop details below T (data units)")
    target.add_argument("--target-ratio", type=float, help="source bytes / GPU bytes")
    target.add_argument("--target-psnr", type=float, help="dB, measured (default 40)")
    target.add_argument("--lossless", action="store_true", help="drop nothing, f32")
    p.add_argument(
        "--quant",
        choices=["auto", "f32", "f16", "u8"],
        default="auto",
        help="coefficients (auto: u8 for integer sources, f16 for float)",
    )
    p.add_argument("--base-levels", type=_base_levels, default="auto", metavar="auto|N")
    p.add_argument("--max-width", type=int, default=16384, help="max texture width (pow2)")
    p.add_argument("--shape", type=_shape, help="raw input: shape, e.g. 512,512,140")
    p.add_argument("--dtype", help="raw input: numpy dtype, e.g. uint16 or >i2")
    p.add_argument("--channels-last", action="store_true", help=".npy: last axis is channels")
    p.add_argument("--material", help="BRDF zip: material name")
    p.add_argument(
        "--nonfinite",
        type=float,
        metavar="VALUE",
        help="replace NaN/Inf with VALUE (default: refuse them)",
    )
    args = p.parse_args(argv)

    def body() -> int:
        from wavetex.encoder.encoding import EncodeOptions, encode_dataset
        from wavetex.encoder.readers import read_dataset

        _check_output(args.output, (".wct",))
        width = args.max_width
        if width < 1 or width & (width - 1):
            raise InputError(f"--max-width {width} is not a power of two")
        ds = read_dataset(
            args.input,
            kind=args.kind,
            shape=args.shape,
            dtype=args.dtype,
            channels_last=args.channels_last,
            material=args.material,
        )
        options = EncodeOptions(
            lossless=args.lossless,
            threshold=args.threshold,
            target_ratio=args.target_ratio,
            target_psnr=args.target_psnr,
            quant=args.quant,
            base_levels=args.base_levels,
            max_width=width,
            nonfinite=args.nonfinite,
        )
        update, close = _progress_bar()
        try:
            encoded = encode_dataset(ds, options, progress=update)
        finally:
            close()
        encoded.write(str(args.output))
        print(_summary(encoded.manifest.to_json(), args.output))
        return 0

    return run_command(body)


def info_record(m: dict[str, Any]) -> dict[str, Any]:
    """The flat record ``wavetex info --json`` prints, from a manifest's JSON form."""
    stats = m.get("stats", {})
    return {
        "kind": m["kind"],
        "name": m["name"],
        "shape": m["shape"],
        "channels": m["channels"],
        "dtype": m["source_dtype"],
        "levels": m["levels"],
        "base_levels": m["base_levels"],
        "quant": m["quant"],
        "node_count": m["node_count"],
        "texture_width": m["texture_width"],
        **{
            k: stats.get(k)
            for k in (
                "gpu_bytes",
                "source_bytes",
                "ratio",
                "bits_per_texel",
                "rms",
                "psnr",
                "max_abs_error",
                "peak",
                "encode_seconds",
            )
        },
        "selection": m.get("selection", {}),
        "version": m["version"],
    }


def _summary(m: dict[str, Any], path: object) -> str:
    r = info_record(m)
    psnr = "exact" if r["psnr"] is None else f"{r['psnr']:.2f} dB"
    return (
        f"{path}: {r['kind']} {'x'.join(map(str, r['shape']))} x{r['channels']} {r['dtype']}, "
        f"{r['levels']} levels (base {r['base_levels']}), {r['quant']}, {r['node_count']} nodes, "
        f"{r['gpu_bytes']} GPU bytes, ratio {r['ratio']:.2f}, PSNR {psnr}, "
        f"max error {r['max_abs_error']:.4g}, {r['encode_seconds']:.2f} s"
    )


def info_main(argv: Sequence[str]) -> int:
    """``wavetex info FILE.wct [--json]``."""
    p = argparse.ArgumentParser(prog="wavetex info", description="Describe a .wct container")
    p.add_argument("file", type=Path)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    args = p.parse_args(argv)

    def body() -> int:
        from wavetex.encoder.container import Container

        m = Container.open(args.file).manifest.to_json()
        print(json.dumps(info_record(m), indent=2) if args.json else _summary(m, args.file))
        return 0

    return run_command(body)


def decode_main(argv: Sequence[str]) -> int:
    """``wavetex decode FILE.wct -o OUT.(npy|png|exr|tif) [--level L]``."""
    p = argparse.ArgumentParser(prog="wavetex decode", description="Decode a .wct container")
    p.add_argument("file", type=Path)
    p.add_argument("-o", "--output", required=True, type=Path)
    p.add_argument("--level", type=int, help="level to decode (default: finest)")
    args = p.parse_args(argv)

    def body() -> int:
        from wavetex.encoder.container import Container
        from wavetex.encoder.decoder import decode

        _check_output(args.output, (".npy", ".png", ".exr", ".tif", ".tiff"))
        container = Container.open(args.file)
        m = container.manifest
        if args.level is not None and not 0 <= args.level <= m.levels:
            raise InputError(f"--level {args.level} outside 0..{m.levels}")
        data = decode(container, args.level)
        write_array(args.output, data, np.dtype(m.source_dtype))
        print(f"{args.output}: {'x'.join(map(str, data.shape[:-1]))} x{data.shape[-1]}")
        return 0

    return run_command(body)


def write_array(path: Path, data: np.ndarray, source_dtype: np.dtype) -> None:
    """Write ``data`` ``(*shape, C)`` float32 atomically: .npy as float32 in the original
    shape (a trailing channel axis of 1 dropped); images (2D only) through OpenImageIO in the
    source's integer type (rounded, clipped) or as float32."""
    suffix = path.suffix.lower()
    if suffix == ".npy":
        array = data[..., 0] if data.shape[-1] == 1 else data
        _atomic(path, lambda tmp: np.save(tmp, array.astype(np.float32)))
        return
    if data.ndim != 3:
        raise InputError(f"{path}: {data.ndim - 1}D data can be decoded to .npy only")
    if suffix == ".png" and source_dtype not in (np.dtype(np.uint8), np.dtype(np.uint16)):
        raise InputError(
            f"{path}: PNG holds 8/16-bit integers; decode {source_dtype} data to .exr, .tif or .npy"
        )
    if suffix == ".exr":
        pixels = data.astype(np.float32)
    elif np.issubdtype(source_dtype, np.integer) and source_dtype.itemsize <= 2:
        info = np.iinfo(source_dtype)
        pixels = np.clip(np.rint(data), info.min, info.max).astype(source_dtype)
    else:
        pixels = data.astype(np.float32)
    _atomic(path, lambda tmp: _write_image(tmp, pixels))


def _write_image(path: str, pixels: np.ndarray) -> None:
    import OpenImageIO as oiio

    kinds = {
        np.uint8: oiio.UINT8,
        np.uint16: oiio.UINT16,
        np.int16: oiio.INT16,
        np.int8: oiio.INT8,
        np.float32: oiio.FLOAT,
    }
    height, width, channels = pixels.shape
    out = oiio.ImageOutput.create(path)
    if out is None:
        raise InputError(f"{path}: cannot write ({oiio.geterror()})")
    spec = oiio.ImageSpec(width, height, channels, kinds[pixels.dtype.type])
    ok = out.open(path, spec) and out.write_image(np.ascontiguousarray(pixels))
    out.close()
    if not ok:
        raise InputError(f"{path}: cannot write ({out.geterror() or oiio.geterror()})")


def _atomic(path: Path, write: Callable[[str], None]) -> None:
    """Write through ``write(tmp)`` to a temporary name beside ``path``, then rename."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    os.chmod(tmp, new_file_mode())
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
