"""wavetex: streaming wavelet-compressed textures (the package's public surface).

Put datasets far larger than GPU memory onto a GPU as sparse Haar wavelet trees packed
into textures, stored in one ``.wct`` container::

    import wavetex

    encoded = wavetex.encode("photo.jpg", "photo.wct", target_ratio=6)  # or an array
    container = wavetex.open("photo.wct")           # or http://HOST/v1/datasets/ID
    image = wavetex.decode(container, level=8)      # (*shape, C) float32
    values = wavetex.sample(container, [[0.5, 0.5]])  # (m, C) float32 at normalized points

``encode(source, output=None, **options)``
    ``source``: an array ``(*shape, C)`` (channels last, C in 1..4: a grayscale image
    is ``(H, W, 1)``; ``kind="image"`` for a photo's color handling) or anything
    ``wavetex encode`` reads (a path, ``fits.zip#NAME``, ``analytic:NAME``). ``options``:
    those of ``wavetex encode`` with underscores (:mod:`wavetex.encoder.options`: e.g.
    ``target_psnr``, ``target_ratio``, ``threshold``, ``lossless``, ``quant``, and the
    reader's ``kind``, ``shape``, ``dtype``, ``channels_last``, ``material``). Writes
    ``output`` when given; returns the :class:`~wavetex.encoder.encoding.Encoded`
    (``.manifest`` with measured ``stats``, ``.container()``, ``.write(path)``).
``open(path_or_url)``
    A :class:`~wavetex.encoder.container.Container` (memory-mapped), or for a URL a
    remote one that fetches only the bytes read (needs the ``remote`` extra).
``decode(source, level=None)``
    The dataset at ``level`` (default: the finest), ``(*shape, C)`` float32; ``source``
    is a container, an :class:`Encoded`, a path or a URL. Levels count up from the
    coarsest: level 0 is one texel per axis, ``manifest.levels`` the full resolution
    (the reverse of mipmap numbering).
``sample(source, points, level=None, filter="nearest")``
    Values at ``points`` ``(m, n)`` (normalized to [0, 1] per axis, array axis order),
    ``(m, C)`` float32, as the GLSL sampler computes them.
``__version__``
    The installed version (the project's metadata, its one place).

Importing ``wavetex`` is cheap: the encoder, the decoder and even the version (from the
project's metadata) load on first use.
"""

from __future__ import annotations

import contextlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import os
    from collections.abc import Iterator

    import numpy as np
    from numpy.typing import ArrayLike, NDArray

    from wavetex.encoder.container import Container, Kind
    from wavetex.encoder.encoding import Encoded

__all__ = ["__version__", "decode", "encode", "open", "sample"]


def __getattr__(name: str) -> Any:
    """``__version__``, read on first use from the project's metadata (its one place,
    pyproject.toml), so that importing wavetex stays cheap."""
    if name == "__version__":
        from importlib.metadata import PackageNotFoundError, version

        try:
            value = version("wavetex")
        except PackageNotFoundError:  # run from a tree that is not installed
            value = "0+unknown"
        globals()["__version__"] = value
        return value
    raise AttributeError(f"module 'wavetex' has no attribute {name!r}")


def encode(
    source: ArrayLike | str | os.PathLike[str],
    output: str | os.PathLike[str] | None = None,
    **options: Any,
) -> Encoded:
    """Encode ``source`` (an array or an input ``wavetex encode`` reads) with the options
    of ``wavetex encode``; write ``output`` when given (module docstring)."""
    import os

    import numpy as np

    from wavetex.encoder.encoding import EncodeOptions, encode_dataset
    from wavetex.encoder.encoding import encode as encode_array
    from wavetex.encoder.errors import InputError
    from wavetex.encoder.options import ENCODE_OPTIONS, check_exclusive

    names = {s.name for s in ENCODE_OPTIONS} | {"color"}
    unknown = sorted(set(options) - names)
    if unknown:
        raise InputError(f"unknown encode options {', '.join(unknown)}")
    check_exclusive(options)
    reader = {s.name: options.pop(s.name) for s in ENCODE_OPTIONS if s.reader and s.name in options}
    encode_options = EncodeOptions(**options)
    if isinstance(source, (str, os.PathLike)):
        from wavetex.encoder.readers import read_dataset

        encoded = encode_dataset(read_dataset(source, **reader), encode_options)
    else:
        if set(reader) - {"kind"}:
            raise InputError(f"{', '.join(sorted(set(reader) - {'kind'}))}: for files only")
        kind: Kind = reader.get("kind") or "array"
        encoded = encode_array(np.asarray(source), encode_options, kind=kind, name=kind)
    if output is not None:
        encoded.write(os.fspath(output))
    return encoded


def open(path_or_url: str | os.PathLike[str]) -> Container:  # noqa: A001 (like io.open)
    """The container at a path or a dataset URL (module docstring)."""
    import os

    from wavetex.encoder.cli import open_container

    return open_container(os.fspath(path_or_url))


def _container(source: Any) -> Container:
    from wavetex.encoder.container import Container
    from wavetex.encoder.encoding import Encoded

    if isinstance(source, Container):
        return source
    if isinstance(source, Encoded):
        return source.container()
    return open(source)


@contextlib.contextmanager
def _opened(source: Any) -> Iterator[Container]:
    """:func:`_container` of ``source``, closed after use when opened here (a path or URL:
    a remote container's connection)."""
    container = _container(source)
    try:
        yield container
    finally:
        close = getattr(container, "close", None)
        if container is not source and callable(close):
            close()


def decode(
    source: Any, level: int | None = None, max_memory: int | None = None
) -> NDArray[np.float32]:
    """The dataset at ``level`` (default: the finest) as ``(*shape, C)`` float32. A decode
    needing more than ``max_memory`` bytes (default: half the physical memory, or what
    ``RLIMIT_AS`` leaves) is refused before anything is fetched or decoded, with
    :class:`~wavetex.encoder.errors.MemoryLimitError` (a ``MemoryError``)."""
    from wavetex.encoder.decoder import check_memory, memory_limit
    from wavetex.encoder.decoder import decode as decode_container

    with _opened(source) as container:
        m = container.manifest
        level = m.levels if level is None else level
        limit = memory_limit() if max_memory is None else max_memory
        if 0 <= level <= m.levels:  # out of range: the decoder says so
            check_memory(m, level, limit, path=container.path)
        container.require(m.levels)  # a URL: fetch (the decoder checks it all)
        return decode_container(container, level, max_memory=limit)


def sample(
    source: Any, points: ArrayLike, level: int | None = None, filter: str = "nearest"
) -> NDArray[np.float32]:
    """Values at ``points`` ``(m, n)`` (normalized, array axis order): ``(m, C)`` float32."""
    import numpy as np

    from wavetex.encoder.decoder import sample as sample_container
    from wavetex.encoder.errors import InputError
    from wavetex.encoder.vocabulary import FILTERS

    if filter not in FILTERS:
        raise InputError(f"unknown filter {filter!r}: use nearest or linear")
    with _opened(source) as container:
        array = np.asarray(points, np.float64)
        dims = container.manifest.dims
        if array.ndim != 2 or array.shape[1] != dims:
            raise InputError(f"points of shape {array.shape}: expected (m, {dims})")
        container.require(container.manifest.levels)
        return sample_container(container, array, level, filter)
