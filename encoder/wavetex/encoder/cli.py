"""The ``wavetex`` command: a small dispatcher plus the encoder's own subcommands.

Each part of wavetex registers subcommands as entry points in the group
``wavetex.commands`` (``name = "module:function"``, the function taking ``argv`` and
returning an exit status). The dispatcher imports only the one it runs, so the base
never imports the parts built on it; ``wavetex --help`` describes each command from
:data:`SUMMARIES` (a command registered elsewhere: the first line of its docstring).

Exit status: 0 success, 2 a user error (one line on stderr, ``wavetex: error: ...``, no
traceback, for bad flags too), 130 interrupted.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, replace
from importlib.metadata import entry_points
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn

from wavetex.encoder.errors import InputError, WavetexError
from wavetex.encoder.options import (
    TILED_SAMPLES,
    add_encode_arguments,
    add_run_arguments,
    option_values,
    parse_byte_count,
    parse_scheduler,
    run_values,
)

if TYPE_CHECKING:
    from wavetex.encoder.container import Container

GROUP = "wavetex.commands"
SUMMARIES = {  # one line per command for `wavetex --help`, without importing any of them
    "encode": "encode an image, volume, BRDF or array into a .wct container",
    "info": "describe a .wct container (a file or a dataset URL)",
    "decode": "decode a .wct container (a file or a dataset URL) to .npy, .png, .exr, .tif",
    "render": "draw a container with the GLSL sampler and write the frame as a PNG",
    "validate": "check that the numpy, ONNX and GLSL decoders agree on a container",
    "serve": "run the HTTP service: uploads, encode jobs, range reads of blobs",
    "upload": "upload a file to a server, encode it there and print the dataset URL",
    "ls": "list a server's datasets",
    "demo": "the whole path on this machine: encode, serve, stream and render samples",
    "bench": "run the benchmarks and write their tables",
    "export": "write a container's levels as OME-Zarr multiscales or a KTX2 texture",
}


def version() -> str:
    """The installed package's version (one place: the project metadata)."""
    import wavetex

    return str(wavetex.__version__)


def _one_line_error(parser: argparse.ArgumentParser, message: str) -> NoReturn:
    name = parser.prog.removeprefix("wavetex").strip()
    parser.exit(2, f"wavetex: error: {name + ': ' if name else ''}{message}\n")


class CommandParser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose usage errors are one line, ``wavetex: error: ...``, and
    status 2 (argparse's own prints the usage first)."""

    def error(self, message: str) -> NoReturn:
        _one_line_error(self, message)


@contextmanager
def one_line_usage_errors() -> Iterator[None]:
    """While a command runs, every ``ArgumentParser`` reports usage errors as
    :class:`CommandParser` does, so commands from any part behave alike."""
    saved = argparse.ArgumentParser.error
    argparse.ArgumentParser.error = _one_line_error  # type: ignore[method-assign,assignment]
    try:
        yield
    finally:
        argparse.ArgumentParser.error = saved  # type: ignore[method-assign]


def _commands() -> dict[str, Any]:
    return {ep.name: ep for ep in entry_points(group=GROUP)}


def _summary_of(name: str, ep: Any) -> str:
    if name in SUMMARIES:
        return SUMMARIES[name]
    try:  # a command from another distribution: its docstring, loaded only for --help
        doc = ep.load().__doc__ or ""
    except Exception:
        return ""
    return doc.strip().splitlines()[0] if doc.strip() else ""


def usage(commands: dict[str, Any]) -> str:
    """``wavetex --help``: one line per command."""
    width = max(map(len, commands), default=0)
    lines = [f"  {n:<{width}}  {_summary_of(n, commands[n])}".rstrip() for n in sorted(commands)]
    return (
        "usage: wavetex [-h] [-V] COMMAND [ARGS...]\n\n"
        "Streaming wavelet-compressed textures: encode datasets into .wct containers,\n"
        "serve them over HTTP and render them with the GLSL sampler.\n\n"
        "commands:\n" + "\n".join(lines) + "\n\n"
        "options:\n  -h, --help     show this message and exit\n"
        "  -V, --version  print the version and exit\n\n"
        "`wavetex COMMAND --help` describes a command's options."
    )


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``wavetex``: ``wavetex COMMAND [ARGS...]``."""
    try:
        return _dispatch(list(sys.argv[1:] if argv is None else argv))
    except BrokenPipeError:  # e.g. `wavetex info --json | head`: the reader left, no error
        # stdout is gone: point it at /dev/null so the interpreter's final flush is quiet
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


def _dispatch(args: list[str]) -> int:
    if args and args[0] in ("-V", "--version"):
        print(f"wavetex {version()}")
        return 0
    commands = _commands()
    if not args or args[0] in ("-h", "--help"):
        print(usage(commands), file=sys.stdout if args else sys.stderr)
        return 0 if args else 2
    name, rest = args[0], args[1:]
    if name not in commands:
        what = "option" if name.startswith("-") else "command"
        print(
            f"wavetex: error: unknown {what} {name!r} (commands: {', '.join(sorted(commands))})",
            file=sys.stderr,
        )
        return 2
    with one_line_usage_errors():
        return int(commands[name].load()(rest) or 0)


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


OPENERS = "wavetex.openers"  # entry points: URL scheme -> a function opening a container


def url_scheme(text: str) -> str | None:
    """The scheme of a URL (``http``), or None for a path."""
    scheme, sep, _ = text.partition("://")
    return scheme.lower() if sep and scheme.isalpha() else None


PIN_HELP = (
    "refuse any manifest but the one with this sha256 (what 'wavetex info' prints for the"
    " file you uploaded)"
)


def open_container(path_or_url: str | Path, manifest_sha256: str | None = None) -> Container:
    """A local ``.wct`` file, or a container by URL (``http(s)://HOST/v1/datasets/ID``).

    A URL is opened by the entry point of its scheme in the group ``wavetex.openers``
    (the client registers :class:`wavetex.client.remote.RemoteContainer` for http and
    https), loaded only for a URL. A remote container fetches what ``require(level)``
    asks for; the caller closes it with :func:`close_container`. ``manifest_sha256``
    (hex) pins the manifest: any other is refused."""
    text = str(path_or_url)
    scheme = url_scheme(text)
    if scheme is None:
        from wavetex.encoder.container import Container
        from wavetex.encoder.container import manifest_sha256 as digest

        local = Container.open(Path(text))
        actual = digest(local.manifest.to_json())
        if manifest_sha256 is not None and actual != manifest_sha256.strip().lower():
            raise InputError(
                f"{text}: the manifest's sha256 is {actual}, not {manifest_sha256[:70]!r}"
                " (the pinned manifest sha256)"
            )
        return local
    found = entry_points(group=OPENERS, name=scheme)
    if not found:
        raise InputError(f"{text}: wavetex reads no {scheme}:// URLs")
    try:
        opener = next(iter(found)).load()
    except ImportError as exc:
        raise InputError(
            f"{text}: reading a URL needs the remote extra: pip install 'wavetex[remote]' ({exc})"
        ) from None
    pin = {} if manifest_sha256 is None else {"manifest_sha256": manifest_sha256.strip().lower()}
    container: Container = opener(text, **pin)
    return container


def close_container(container: Container) -> None:
    """Close what :func:`open_container` opened (a remote container's connection)."""
    close = getattr(container, "close", None)
    if callable(close):
        close()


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


INPUT_HELP = "image, volume, .npy, raw, MERL .binary, BRDF zip[#NAME], or analytic:NAME[:RES]"
# the least an encode holds per input sample: its RSS for a constant 16384x16384 uint8
# image, the sparsest tree there is (2.3 GB, 8.6 bytes per sample; tracemalloc's peak is
# 16 or more per sample for any data, tests/encoder/test_input_bounds.py)
ENCODE_BYTES_PER_SAMPLE = 8
MAX_MEMORY_HELP = "refuse work needing more memory (e.g. 512M, 4G; default: half the RAM)"
MEMORY_FLAG = "--memory-limit"  # encode's budget (--max-memory: its older name, the same)


def check_encode_memory(
    path: str, samples: int | None, limit: int, remedy: str = "raise the bound with --max-memory"
) -> None:  # the default names the decode's and the older encode flag (tests hold its words)
    """Refuse, before reading it, an input whose declared ``samples`` need at least
    ``samples * ENCODE_BYTES_PER_SAMPLE`` bytes to encode, more than ``limit`` (a small
    file declaring a huge shape: a decompression bomb); the message ends with ``remedy``."""
    from wavetex.encoder.decoder import format_bytes
    from wavetex.encoder.errors import MemoryLimitError

    if samples is None or samples * ENCODE_BYTES_PER_SAMPLE <= limit:
        return
    raise MemoryLimitError(
        f"{path}: declares {samples} samples, whose encode needs at least "
        f"{format_bytes(samples * ENCODE_BYTES_PER_SAMPLE)} of memory, over the bound of "
        f"{format_bytes(limit)}; {remedy}"
    )


SCHEDULER_ENV = "WAVETEX_DASK_SCHEDULER"  # a scheduler address when --scheduler names none
SMALLEST_TILE = 64  # the least tile a refusal suggests
# what dask.distributed raises when a worker dies or its connection drops mid-encode
DASK_FAILURES = frozenset({"KilledWorker", "CommClosedError", "FutureCancelledError"})


@dataclass(frozen=True, kw_only=True)
class TiledRun:
    """How a tiled encode runs: ``tile`` texels per axis, ``workers`` local (threads, or
    processes), or a ``scheduler`` address (the workers are the cluster's: not counted)."""

    tile: int
    workers: int
    processes: bool
    scheduler: str | None


def tiled_memory(
    shape: tuple[int, ...], channels: int, run: TiledRun, held: int = 0, dtype: Any = "float32"
) -> int:
    """The peak bytes of a tiled encode of data ``(*shape, channels)`` of ``dtype``, all
    processes summed (:func:`wavetex.encoder.tiled.tiled_memory_need`: the client, a
    local cluster's workers and their tiles in work; the container is written as it is
    produced), plus ``held`` bytes of input already in memory (an input read whole)."""
    from wavetex.encoder.tiled import tiled_memory_need

    need = tiled_memory_need(
        shape,
        channels,
        dtype,
        tile=run.tile,
        workers=run.workers,
        processes=run.processes,
        scheduler=run.scheduler,
    )
    return int(need) + held


def check_tiled_memory(
    path: str,
    shape: tuple[int, ...],
    channels: int,
    run: TiledRun,
    limit: int,
    held: int = 0,
    bound: str = f"raise the bound with {MEMORY_FLAG}",
    flags: bool = True,
    dtype: Any = "float32",
) -> None:
    """Refuse, before any tile is read, a tiled encode whose :func:`tiled_memory` is over
    ``limit``, in one line naming the need, the tile and workers that fit (or that none
    does: the merged tree is held whole; not with ``flags=False``, a server's job, whose
    uploader sets neither) and ``bound``: how to raise the bound."""
    from wavetex.encoder.decoder import format_bytes
    from wavetex.encoder.errors import MemoryLimitError

    need = tiled_memory(shape, channels, run, held, dtype)
    if need <= limit:
        return
    how = f"tiles of {run.tile} texels per axis"
    if run.scheduler is None:
        how += f", {run.workers} {'process' if run.processes else 'thread'}"
        how += "" if run.workers == 1 else "es" if run.processes else "s"
    fits = None
    for workers in range(run.workers, 0, -1):
        tile = run.tile
        while tile >= SMALLEST_TILE and fits is None:
            smaller = replace(run, tile=tile, workers=workers)
            if tiled_memory(shape, channels, smaller, held, dtype) <= limit:
                fits = smaller
            tile //= 2
        if fits is not None:
            break
    if fits is not None:
        fitting = f"--tile {fits.tile} --workers {fits.workers} fits"
    else:
        least = replace(run, tile=SMALLEST_TILE, workers=1)
        fitting = (
            f"no tile fits: tiles of {SMALLEST_TILE} on 1 worker need about "
            f"{format_bytes(tiled_memory(shape, channels, least, held, dtype))}"
        )
    remedy = f"{fitting}, or {bound}" if flags else bound
    raise MemoryLimitError(
        f"{path}: a tiled encode of {math.prod(shape) * channels} samples ({how}) needs "
        f"about {format_bytes(need)}, over the bound of {format_bytes(limit)}; {remedy}"
    )


def tiles_asked(run: dict[str, Any]) -> bool:
    """Whether the flags ask for tiles: ``--tile N``, ``--workers``, ``--processes`` or
    ``--scheduler`` (the variable alone does not: it names where tiles run)."""
    asked = run["scheduler"] is not None or run["workers"] is not None
    return asked or bool(run["processes"]) or isinstance(run["tile"], int)


def choose_tiled(
    tile: int | str, asked: bool, samples: int | None, limit: int, tiled_need: int | None
) -> bool:
    """The rule of ``--tile``: tiles when asked for (:func:`tiles_asked`), none for
    ``none``; for ``auto`` tiles when the input declares more than
    :data:`~wavetex.encoder.options.TILED_SAMPLES` samples, or when its whole-array encode
    would need more than ``limit`` (:func:`check_encode_memory`'s bound) and the tiled
    one (``tiled_need``, :func:`tiled_memory`) fits; so small inputs encode as they always
    have (a tiled container is the whole one's anyway, but slower to make when small)."""
    if asked or tile == "none":
        return asked
    if samples is None:  # nothing declared (a BRDF, an analytic table): as ever
        return False
    if samples > TILED_SAMPLES:
        return True
    whole_fits = samples * ENCODE_BYTES_PER_SAMPLE <= limit
    return not whole_fits and tiled_need is not None and tiled_need <= limit


def _chunked_source(path: str, reader: dict[str, Any]) -> Any:
    """The input as a :class:`~wavetex.encoder.sources.FileSource` (read a region at a
    time), or None where no chunked reader reads it (it is then read whole)."""
    from wavetex.encoder import sources

    if reader.get("material") is not None or path.startswith("analytic:"):
        return None
    keys = {k: v for k, v in reader.items() if k != "material"}
    if url_scheme(path) is None:  # workers reopen it by name, from another directory
        path = os.path.abspath(path)
    try:
        return sources.open_source(path, **keys)
    except InputError:  # no chunked reader (or a file it cannot read): the whole reader
        return None


@dataclass(frozen=True, kw_only=True)
class EncodeRun:
    """How an encode runs: what :func:`encode_input`, the one rule of ``wavetex encode``
    and of the server's encode jobs, decides from. ``tile`` is ``--tile`` (auto, none or
    texels per axis); a tiled encode runs on a local cluster of ``workers`` (default: the
    CPU count) threads, or processes with ``processes``, or on the dask.distributed
    ``scheduler`` at that address; ``forced``: tiles were asked for
    (:func:`tiles_asked`). ``limit`` is the memory budget in bytes, ``bound`` how to
    raise it (the words a refusal ends with), ``flags`` whether a refusal may name the
    ``--tile``/``--workers`` that fit (not for a server's job: its uploader sets none)."""

    tile: int | str = "auto"
    workers: int | None = None
    processes: bool = False
    scheduler: str | None = None
    forced: bool = False
    limit: int
    bound: str = f"raise the bound with {MEMORY_FLAG}"
    flags: bool = True


@dataclass(frozen=True)
class EncodedFile:
    """What :func:`encode_input` wrote: the container's ``manifest`` (JSON form), whether
    it was made in tiles, and the words the command's output line ends with."""

    manifest: dict[str, Any]
    tiled: bool
    note: str


def encode_input(
    path: str,
    output: Path,
    reader: dict[str, Any],
    options: Any,
    run: EncodeRun,
    *,
    progress: Callable[[float, str], None] | None = None,
    check_shape: Callable[[tuple[int, ...]], None] | None = None,
) -> EncodedFile:
    """Encode the input at ``path`` into the container ``output``, whole or in tiles by
    the rule of ``--tile`` (:func:`choose_tiled`), its memory computed and refused beyond
    ``run.limit`` before any pixel is read (:func:`check_encode_memory`,
    :func:`check_tiled_memory`). ``reader``: the read_dataset keywords of
    :data:`~wavetex.encoder.options.ENCODE_OPTIONS`, ``options`` the
    :class:`~wavetex.encoder.encoding.EncodeOptions`. ``check_shape`` sees the spatial
    shape as soon as it is known (a header, the chunked source), and again once an input
    without one is read (a server's ``WAVETEX_MAX_*`` limits).

    A tiled encode reads the input a region at a time where
    :func:`wavetex.encoder.sources.open_source` can (raw and ``.npy`` through memory
    maps, tiled TIFF, Zarr, NIfTI, SRTM mosaics); otherwise it is read whole first."""
    from wavetex.encoder.readers import declared_samples, declared_shape

    report = progress or (lambda fraction, stage: None)
    source = _chunked_source(path, reader)
    try:
        tile = run.tile if isinstance(run.tile, int) else None
        header: dict[str, Any] = {k: reader[k] for k in ("kind", "shape", "channels_last")}
        dtype: Any = "float32"  # of an input read whole: at most 4 bytes a sample
        if source is not None:
            samples, held, dtype = source.size, 0, source.dtype
            shape: tuple[int, ...] | None = tuple(source.shape[:-1])
        else:  # read whole: held in memory beside the tiles
            samples = declared_samples(path, **header)
            shape = declared_shape(path, **header) if samples else None
            held = 4 * (samples or 0)
        if shape and check_shape is not None:  # before any pixel is read
            check_shape(shape)
        channels = samples // math.prod(shape) if shape and samples else 0
        run_tiles = _tiled_run(shape, channels, tile, run) if shape and channels else None
        need = None
        if run_tiles is not None:
            need = tiled_memory(shape or (), channels, run_tiles, held, dtype)
        tiled = choose_tiled(run.tile, run.forced, samples, run.limit, need)
        if tiled and run_tiles is not None:  # up front: before any tile is read
            check_tiled_memory(path, shape or (), channels, run_tiles, run.limit, held,
                               run.bound, run.flags, dtype)  # fmt: skip
        if tiled and source is not None:  # written as it is produced
            encoded, note = _encode_tiled(path, source, options, tile, run, report, output)
        else:
            whole = source if _only_chunked(path, source) else None
            encoded, note = _encode_read(path, reader, options, tiled, tile, run, samples,
                                         report, output, whole, check_shape)  # fmt: skip
    finally:
        if source is not None:
            source.close()
    return EncodedFile(encoded.manifest.to_json(), tiled, note)


def encode_main(argv: Sequence[str]) -> int:
    """``wavetex encode INPUT -o OUT.wct [options]``.

    Small inputs are encoded whole (:func:`wavetex.encoder.encoding.encode_dataset`);
    with ``--tile auto`` (the default) an input of more than
    :data:`~wavetex.encoder.options.TILED_SAMPLES` samples, or whose whole-array encode
    would exceed ``--memory-limit``, is encoded in tiles on Dask
    (:func:`wavetex.encoder.tiled.encode_tiled`; the same container), read a region at a
    time where :func:`wavetex.encoder.sources.open_source` can. ``--tile N``,
    ``--workers``, ``--processes`` and ``--scheduler`` ask for tiles; ``--tile none`` for
    the whole array. Either path's memory is computed first and refused beyond
    ``--memory-limit`` (``--max-memory``, its older name) in one line
    (:func:`encode_input`, the rule the server's jobs follow too)."""
    p = CommandParser(prog="wavetex encode", description="Encode a dataset into .wct")
    p.add_argument("input", help=INPUT_HELP)
    p.add_argument("-o", "--output", required=True, type=Path, help="output .wct file")
    add_encode_arguments(p)
    add_run_arguments(p)
    args = p.parse_args(argv)
    # a refusal names the flag as given (the older name where that was used)
    older = any(a == "--max-memory" or a.startswith("--max-memory=") for a in argv)

    def body() -> int:
        from wavetex.encoder.decoder import memory_limit
        from wavetex.encoder.encoding import EncodeOptions
        from wavetex.encoder.output import check_output

        check_output(args.output, (".wct",))
        reader, given = option_values(args)
        run = run_values(args)
        width = given["max_width"]
        if width < 1 or width & (width - 1):
            raise InputError(f"--max-width {width} is not a power of two")
        limit = run["memory_limit"] or memory_limit()
        options = EncodeOptions(**given)
        options.mode()  # a bad target: refused before anything is read
        forced = tiles_asked(run)
        if forced and run["tile"] == "none":
            raise InputError("--tile none encodes the whole array: it takes no --workers, "
                             "--processes or --scheduler")  # fmt: skip
        how = EncodeRun(
            tile=run["tile"],
            workers=run["workers"],
            processes=run["processes"],
            scheduler=run["scheduler"] or scheduler_from_env(),
            forced=forced,
            limit=limit,
            bound=f"raise the bound with {'--max-memory' if older else MEMORY_FLAG}",
        )
        update, close = _progress_bar()
        try:
            done = encode_input(args.input, args.output, reader, options, how, progress=update)
        finally:
            close()
        print(_summary(done.manifest, args.output) + done.note)
        return 0

    return run_command(body)


def scheduler_from_env(variable: str = SCHEDULER_ENV) -> str | None:
    """The scheduler address ``$WAVETEX_DASK_SCHEDULER`` names (None when unset or empty;
    a malformed one: one :class:`InputError` line naming the variable)."""
    text = os.environ.get(variable) or None
    if text is None:
        return None
    try:
        return parse_scheduler(text)
    except ValueError as exc:
        raise InputError(f"${variable}: {exc}") from None


def _tiled_run(shape: tuple[int, ...], channels: int, tile: int | None,
               run: EncodeRun) -> TiledRun:  # fmt: skip
    from wavetex.encoder.tiled import default_tile

    return TiledRun(
        tile=tile or default_tile(len(shape), channels),
        workers=run.workers or os.cpu_count() or 1,
        processes=run.processes,
        scheduler=run.scheduler,
    )


def _encode_tiled(path: str, data: Any, options: Any, tile: int | None, run: EncodeRun,
                  progress: Any, output: Path, held: int = 0) -> tuple[Any, str]:  # fmt: skip
    """Encode ``data`` (a source read a region at a time, or a Dataset's array) in tiles
    into ``output`` (written as produced, atomically), after :func:`check_tiled_memory`;
    ``data`` carries the metadata (a FileSource or a Dataset). (Encoded, the words the
    output line ends with: the tiles and workers)."""
    from dataclasses import replace as with_fields

    from wavetex.encoder.tiled import encode_tiled

    array = getattr(data, "data", data)  # a Dataset's array, or the source itself
    shape, channels = tuple(array.shape[:-1]), int(array.shape[-1])
    tiles_run = _tiled_run(shape, channels, tile, run)
    check_tiled_memory(path, shape, channels, tiles_run, run.limit, held, run.bound, run.flags,
                       array.dtype)  # fmt: skip
    if data.nodata is not None and options.nodata is None:
        options = with_fields(options, nodata=data.nodata)  # SRTM voids, as encode_dataset
    try:
        encoded = encode_tiled(
            array,
            options,
            tile=tiles_run.tile,
            scheduler=tiles_run.scheduler,
            processes=tiles_run.processes,
            workers=tiles_run.workers,
            kind=data.kind,
            name=data.name,
            axes=data.axes,
            channel_names=data.channel_names,
            extra=data.extra,
            progress=progress,
            output=output,
        )
    except OSError as exc:  # a worker that cannot read the input, or spill
        raise InputError(f"{path}: the tiled encode failed: {_one_line(exc)}") from None
    except Exception as exc:  # a worker that died: no traceback, nothing written
        if type(exc).__name__ not in DASK_FAILURES:
            raise
        raise InputError(
            f"{path}: the tiled encode failed: a Dask worker died mid-encode "
            f"({type(exc).__name__}: {_one_line(exc)}); nothing was written"
        ) from None
    kind = "processes" if tiles_run.processes else "threads"
    on = tiles_run.scheduler or f"{tiles_run.workers} local {kind}"
    tiles = math.prod(-(-n // tiles_run.tile) for n in shape)
    return encoded, f"; tiled: {tiles} tiles of {tiles_run.tile} texels per axis on {on}"


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split())[:300]


def _only_chunked(path: str, source: Any) -> bool:
    """Whether only the chunked reader reads ``path`` (a Zarr array, a mosaic of SRTM
    tiles): the whole-array path then reads the source whole; else readers.read_dataset
    reads it, as it always has."""
    from wavetex.encoder.sources import HgtMosaic, ZarrSource

    mosaic = isinstance(source, HgtMosaic) and not path.lower().endswith(".hgt")
    return isinstance(source, ZarrSource) or mosaic


def _encode_read(path: str, reader: dict[str, Any], options: Any, tiled: bool,
                 tile: int | None, run: EncodeRun, samples: int | None, progress: Any,
                 output: Path, source: Any = None,
                 check_shape: Any = None) -> tuple[Any, str]:  # fmt: skip
    """An input encoded whole (``--tile none``, or small), or one no chunked reader reads:
    read whole (by ``source`` where only it reads the input), then encoded whole, or in
    tiles (``tiled``), into ``output``."""
    import numpy as np

    from wavetex.encoder.encoding import encode_dataset
    from wavetex.encoder.readers import Dataset, read_dataset

    if not tiled:
        check_encode_memory(path, samples, run.limit, run.bound)
    if source is None:
        ds = read_dataset(path, **reader)
    else:
        ds = Dataset(
            data=np.asarray(source),
            kind=source.kind,
            name=source.name,
            axes=source.axes,
            channel_names=source.channel_names,
            extra=source.extra,
            nodata=source.nodata,
        )
    if check_shape is not None:
        check_shape(tuple(ds.data.shape[:-1]))
    if tiled:
        return _encode_tiled(path, ds, options, tile, run, progress, output,
                             held=ds.data.nbytes)  # fmt: skip
    progress(0.0, "transform")
    encoded = encode_dataset(ds, options, progress=progress)
    del ds
    encoded.write(str(output))
    return encoded, ""


INFO_STATS = (  # the manifest's stats that `info --json` prints, null where absent
    "gpu_bytes",
    "source_bytes",
    "ratio",
    "bits_per_texel",
    "rms",
    "psnr",
    "max_abs_error",
    "peak",
    "encode_seconds",
    # what the PSNR is (wavetex.encoder.metrics): its metric and, for the log domain, the
    # rms it comes from and the relative errors; the valid values' range, display window
    # and counts; the default target's class and a note when it compresses little
    "metric",
    "coded_rms",
    "rms_rel_error",
    "median_rel_error",
    "range",
    "window",
    "valid_samples",
    "void_samples",
    "default_target",
    "note",
)
METRIC_WORDS = {
    "psnr-type-max": "against the type maximum",
    "psnr-valid-range": "against the valid range",
    "psnr-log-domain": "in the log domain (asinh) of the valid range",
}


TEXT_STATS = frozenset({"metric", "note"})
PAIR_STATS = frozenset({"range", "window"})
OBJECT_STATS = frozenset({"default_target"})


def _number(value: Any) -> int | float | None:
    """``value`` when it is a finite number (not a bool), else None."""
    number = isinstance(value, int | float) and not isinstance(value, bool)
    return value if number and math.isfinite(value) else None


def _stat(key: str, value: Any) -> Any:
    """A manifest stat as ``info`` shows it, None where a (crafted) file gives something
    of the wrong type: the stats are what the encoder measured, nothing checks them on
    read, and a string where a number belongs must not end ``info`` in a traceback."""
    if key in TEXT_STATS:
        return value if isinstance(value, str) else None
    if key in OBJECT_STATS:
        return value if isinstance(value, dict) else None
    if key in PAIR_STATS:
        ok = isinstance(value, list | tuple) and len(value) == 2
        pair = [_number(v) for v in value] if ok else [None]
        return None if None in pair else pair
    return _number(value)


def info_record(m: dict[str, Any]) -> dict[str, Any]:
    """The flat record ``wavetex info --json`` prints, from a manifest's JSON form (stats
    of the wrong type: null)."""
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
        **{k: _stat(k, stats.get(k)) for k in INFO_STATS},
        "transform": m.get("transform", {"type": "none"}),
        "nodata": m.get("nodata"),
        "selection": m.get("selection", {}),
        "version": m["version"],
        "fine_levels": m.get("fine_levels", 0),  # version 5: the finest levels at 4 bits
    }


def _psnr_words(r: dict[str, Any]) -> str:
    """``PSNR 52.10 dB against the valid range 605..3175`` (a container of format version 2,
    which does not name its metric: ``PSNR 52.10 dB``)."""
    if r["psnr"] is not None:
        psnr = f"{r['psnr']:.2f} dB"
    else:  # no PSNR: exact when the largest error is 0 (lossless), else not known
        psnr = "exact" if r["max_abs_error"] == 0 else "?"
    words = METRIC_WORDS.get(r["metric"] or "")
    if words is None:
        return f"PSNR {psnr}"
    if r["metric"] == "psnr-type-max":
        return f"PSNR {psnr} {words} {_shown(r['peak'], '.6g')}"
    lo, hi = r["range"] or (None, None)
    span = f" {lo:.6g}..{hi:.6g}" if lo is not None else ""
    text = f"PSNR {psnr} {words}{span}"
    if r["median_rel_error"] is not None:
        text += f", median relative error {r['median_rel_error']:.2g}"
    return text


def _shown(value: float | None, spec: str) -> str:
    """``value`` formatted by ``spec``, ``?`` where it is not known."""
    return "?" if value is None else format(value, spec)


def _summary(m: dict[str, Any], path: object) -> str:
    r = info_record(m)
    channels = f"x{r['channels']}"
    if r["nodata"] is not None:  # the last stored channel is the validity mask
        channels = f"x{r['channels'] - 1} + validity mask"
    voids = f", {r['void_samples']} void samples" if r["void_samples"] else ""
    note = f"; note: {r['note']}" if r["note"] else ""
    quant = r["quant"]
    if r["fine_levels"]:
        quant += f" (finest {r['fine_levels']} at 4 bits)"
    return (
        f"{path}: {r['kind']} {'x'.join(map(str, r['shape']))} {channels} {r['dtype']}, "
        f"{r['levels']} levels (base {r['base_levels']}), {quant}, {r['node_count']} nodes, "
        f"{_shown(r['gpu_bytes'], '')} GPU bytes, ratio {_shown(r['ratio'], '.2f')}, "
        f"{_psnr_words(r)}, max error {_shown(r['max_abs_error'], '.4g')}{voids}, "
        f"{_shown(r['encode_seconds'], '.2f')} s{note}"
    )


def info_main(argv: Sequence[str]) -> int:
    """``wavetex info FILE.wct|URL [--json]``."""
    p = CommandParser(prog="wavetex info", description="Describe a .wct container")
    p.add_argument("file", help="a .wct file, or a dataset URL http://HOST/v1/datasets/ID")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--manifest-sha256", metavar="HEX", help=PIN_HELP)
    args = p.parse_args(argv)

    def body() -> int:
        from wavetex.encoder.container import manifest_sha256

        container = open_container(args.file, args.manifest_sha256)
        try:
            m = container.manifest.to_json()
        finally:
            close_container(container)
        pin = manifest_sha256(m)
        if args.json:
            print(json.dumps({**info_record(m), "manifest_sha256": pin}, indent=2))
        else:
            print(f"{_summary(m, args.file)}\nmanifest sha256 {pin}")
        return 0

    return run_command(body)


def parse_bytes(text: str) -> int:
    """``"512M"`` -> ``536870912`` (:func:`~wavetex.encoder.options.parse_byte_count`),
    an :class:`InputError` naming ``--max-memory`` otherwise."""
    try:
        return parse_byte_count(text)
    except ValueError:
        raise InputError(
            f"--max-memory {text!r} is not a byte count (e.g. 512M, 4G, 1000000)"
        ) from None


def decode_main(argv: Sequence[str]) -> int:
    """``wavetex decode FILE.wct|URL -o OUT.(npy|png|exr|tif) [--level L] [--window LO,HI]
    [--exposure E] [--max-memory BYTES]``: a PNG of data other than 8/16-bit unsigned (or
    with --window or --exposure) is 8-bit through the display mapping
    (``output.png_display``). The memory the decode and the write need is computed from
    the manifest first; beyond ``--max-memory`` (default: half the physical memory) the
    decode is refused in one line naming a coarser level that fits."""
    p = CommandParser(prog="wavetex decode", description="Decode a .wct container")
    p.add_argument("file", help="a .wct file, or a dataset URL http://HOST/v1/datasets/ID")
    p.add_argument("-o", "--output", required=True, type=Path, help=".npy, .png, .exr or .tif")
    p.add_argument("--level", type=int, help="level to decode (default: finest)")
    p.add_argument("--window", metavar="LO,HI", help="8-bit .png: data values shown black..white")
    p.add_argument("--exposure", type=float, help="8-bit .png of float images: radiance scale")
    p.add_argument("--max-memory", metavar="BYTES", help=MAX_MEMORY_HELP)
    p.add_argument("--manifest-sha256", metavar="HEX", help=PIN_HELP)
    args = p.parse_args(argv)

    def body() -> int:
        import numpy as np

        from wavetex.encoder.decoder import check_memory, decode, decode_memory, memory_limit
        from wavetex.encoder.display import parse_exposure, parse_window
        from wavetex.encoder.output import (
            check_output,
            png_display,
            png_uses_display,
            write_array,
            write_memory,
        )

        check_output(args.output, (".npy", ".png", ".exr", ".tif", ".tiff"))
        window, exposure = parse_window(args.window), parse_exposure(args.exposure)
        limit = memory_limit() if args.max_memory is None else parse_bytes(args.max_memory)
        container = open_container(args.file, args.manifest_sha256)
        try:
            m = container.manifest
            if args.level is not None and not 0 <= args.level <= m.levels:
                raise InputError(f"--level {args.level} outside 0..{m.levels}")
            level = m.levels if args.level is None else args.level
            dtype = np.dtype(m.source_dtype)
            uses_display = m.dims == 2 and png_uses_display(args.output, dtype, window, exposure)

            def need_at(lv: int) -> int:  # decoding, then writing what it made
                out = (*m.level_shape(lv), m.data_channels)
                written = math.prod(out) * 4
                written += write_memory(args.output, out, dtype, uses_display)
                return max(decode_memory(m, lv), written)

            # before any fetch or work: a small file may declare a huge shape
            check_memory(m, level, limit, path=args.file, need_at=need_at)
            container.require(m.levels)  # a URL: fetch all (the decoder checks every child word)
            data = decode(container, level, max_memory=limit)
        finally:
            close_container(container)
        display = png_display(args.output, m, data, window, exposure)
        write_array(args.output, data, np.dtype(m.source_dtype), *display)
        print(f"{args.output}: {'x'.join(map(str, data.shape[:-1]))} x{data.shape[-1]}")
        return 0

    return run_command(body)
