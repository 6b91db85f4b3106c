"""An ONNX decoder: the tree walk of ``docs/format.md`` as an ONNX graph, run by onnxruntime.

Written from the format, independently of :mod:`wavetex.encoder.decoder` (which the tests
compare it with). One graph per (level, filter, input kind), built with ``onnx.helper``
at opset 18 and cached:

- inputs: ``points`` ``(m, n)`` float64 (normalized, array axis order) or ``texels``
  ``(m, n)`` int64 (integer coordinates of the level), and the blobs, fed as they are
  stored: ``base`` (the base level walked from, ``(prod S, C)`` float32), ``children``
  (``(words, 2)`` uint32), ``coeffsI`` (``(rows, components)`` float32, float16 or int8)
  and, format version 5, ``fineI`` (``(texels, components)`` uint8, two 4-bit
  coefficients a byte);
- per node level: the child quadrant ``q`` from the coordinate bits (BitShift,
  BitwiseAnd), a Gather of the node's coefficients from each texture that covers the
  level (at a fine level: texel ``(node - fine_start) >> 1`` of each fine texture, the low
  nibble for an even row, the high one for an odd row, sign-extended; 0 for the zero
  group), dequantization ``float(stored) * scale``, the sign table ``sign(j, q)`` gathered
  by ``q``, a sum per channel, and the next node from the (mask, rank) word: popcount by
  the SWAR bit trick on uint32. A clear bit leads to the zero group, which adds 0;
- linear filtering walks the ``2**n`` clamped taps as one batch and blends them with
  float32 weights; the opponent color inverse is a MatMul at the end;
- then, as every decoder (docs/format.md, "Version 3"): the value transform's inverse on
  the data channels (Exp, Sub, Mul), the nodata value where the mask is below 0.5
  (Less, Where), the mask channel dropped (Slice): the output is ``(m, data_channels)``.

Without ``onnx`` and ``onnxruntime`` installed the module imports; using it raises
:class:`~wavetex.encoder.errors.InputError`.
"""

from __future__ import annotations

import importlib.util
import math
from itertools import product
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from wavetex.encoder.color import OPPONENT_INVERSE
from wavetex.encoder.container import BlobSource, Manifest
from wavetex.encoder.errors import InputError
from wavetex.encoder.tree import WORD_BITS, WORD_SHIFT
from wavetex.encoder.vocabulary import FILTERS, Filter

OPSET = 18
CHUNK = 1 << 18  # points per run: bounded temporaries
_NP_TO_ONNX = {"float32": 1, "uint8": 2, "int8": 3, "int64": 7, "float16": 10, "float64": 11}
_UINT32, _UINT64 = 12, 13


def _require() -> tuple[Any, Any]:
    if importlib.util.find_spec("onnx") is None or importlib.util.find_spec("onnxruntime") is None:
        raise InputError("the ONNX decoder needs onnx and onnxruntime: pip install 'wavetex[onnx]'")
    import onnx
    import onnxruntime

    return onnx, onnxruntime


class _Builder:
    """A graph under construction: ``op`` appends a node and returns its output name."""

    def __init__(self, onnx: Any) -> None:
        self.onnx, self.h = onnx, onnx.helper
        self.nodes: list[Any] = []
        self.inits: list[Any] = []
        self._n = 0

    def const(self, value: Any, dtype: str) -> str:
        self._n += 1
        name = f"k{self._n}"
        self.inits.append(self.onnx.numpy_helper.from_array(np.asarray(value, dtype), name))
        return name

    def op(self, kind: str, *inputs: str, **attrs: Any) -> str:
        self._n += 1
        name = f"t{self._n}"
        self.nodes.append(self.h.make_node(kind, list(inputs), [name], **attrs))
        return name

    def i64(self, value: Any) -> str:
        return self.const(value, "int64")

    def u32(self, value: Any) -> str:
        return self.const(value, "uint32")

    def u64(self, value: Any) -> str:
        return self.const(value, "uint64")

    def rowmajor(self, coords: str, shape: tuple[int, ...]) -> str:
        """Flat row-major index ``(m,)`` int64 of int64 coordinates ``(m, n)``."""
        strides = np.cumprod((1, *shape[:0:-1]))[::-1]
        scaled = self.op("Mul", coords, self.i64(strides))
        return self.op("ReduceSum", scaled, self.i64([1]), keepdims=0)

    def popcount(self, x: str) -> str:
        """Set bits of uint32 ``x``: the SWAR bit trick (uint32 arithmetic wraps)."""
        shr = lambda v, k: self.op("BitShift", v, self.u32(k), direction="RIGHT")  # noqa: E731
        band = lambda v, k: self.op("BitwiseAnd", v, self.u32(k))  # noqa: E731
        x = self.op("Sub", x, band(shr(x, 1), 0x55555555))
        x = self.op("Add", band(x, 0x33333333), band(shr(x, 2), 0x33333333))
        x = band(self.op("Add", x, shr(x, 4)), 0x0F0F0F0F)
        return shr(self.op("Mul", x, self.u32(0x01010101)), 24)


def _signs(dims: int, channels: int) -> NDArray[np.float32]:
    """``(Z, K)``: sign(j, q) = (-1)**popcount(j & q) for coefficient k = c*(Z-1) + j-1."""
    z = 1 << dims
    table = [[1 - 2 * (bin(j & q).count("1") & 1) for j in range(1, z)] for q in range(z)]
    return np.tile(np.array(table, np.float32), (1, channels))


def _corners(dims: int) -> NDArray[np.int64]:
    """``(Z, n)``: the offsets of the ``2**n`` linear taps, axis 0 the most significant."""
    return np.array(list(product((0, 1), repeat=dims)), np.int64)


def build_model(m: Manifest, level: int, filter: Filter = "nearest", source: str = "points") -> Any:
    """The ONNX model sampling level ``level`` of a container with manifest ``m``.

    ``source``: ``"points"`` (normalized float64) or ``"texels"`` (int64, nearest only).
    """
    onnx, _ = _require()
    g = _Builder(onnx)
    h, dims, z, chans = onnx.helper, m.dims, 1 << m.dims, m.channels
    size = np.array(m.level_shape(level), np.int64)
    inputs = [h.make_tensor_value_info(source, 11 if source == "points" else 7, ["m", dims])]
    weights = None
    if source == "texels":
        texels = source
    else:
        t = g.op("Mul", source, g.const(np.array(m.shape) / 2.0 ** (m.levels - level), "float64"))
        if filter == "nearest":
            texels = g.op("Cast", g.op("Floor", t), to=7)
        else:
            t = g.op("Sub", t, g.const(0.5, "float64"))
            lo = g.op("Floor", t)
            frac = g.op("Cast", g.op("Sub", t, lo), to=1)  # (m, n) float32
            corners = _corners(dims)
            taps = g.op(
                "Add",
                g.op("Unsqueeze", g.op("Cast", lo, to=7), g.i64([0])),
                g.i64(corners[:, None, :]),
            )  # (Z, m, n)
            texels = g.op("Reshape", taps, g.i64([-1, dims]))
            # per tap and axis: frac where the corner is 1, else 1 - frac; product over axes
            factors = g.op(
                "Where",
                g.const(corners[:, None, :].astype(bool), "bool"),
                g.op("Unsqueeze", frac, g.i64([0])),
                g.op("Unsqueeze", g.op("Sub", g.const(1.0, "float32"), frac), g.i64([0])),
            )
            weights = g.op("ReduceProd", factors, g.i64([2]), keepdims=1)  # (Z, m, 1)
    texels = g.op("Max", g.op("Min", texels, g.i64(size - 1)), g.i64(0))
    value = _walk(g, m, level, texels, inputs)
    if weights is not None:
        value = g.op("Reshape", value, g.i64([z, -1, chans]))
        value = g.op("ReduceSum", g.op("Mul", value, weights), g.i64([0]), keepdims=0)
    if m.color_transform == "opponent":
        inverse = np.eye(chans, dtype=np.float32)
        inverse[:3, :3] = OPPONENT_INVERSE
        value = g.op("MatMul", value, g.const(inverse.T, "float32"))
    value = _to_output(g, m, value)
    g.nodes.append(h.make_node("Identity", [value], ["values"]))
    output = h.make_tensor_value_info("values", 1, ["m", m.data_channels])
    graph = h.make_graph(g.nodes, f"wavetex_L{level}_{filter}", inputs, [output], g.inits)
    return h.make_model(graph, opset_imports=[h.make_opsetid("", OPSET)], producer_name="wavetex")


def _to_output(g: _Builder, m: Manifest, value: str) -> str:
    """``(M, C)`` walked values (after the color inverse) -> ``(M, data_channels)`` in
    source units: ``(exp(y + ln s) - exp(ln s - y)) / 2`` on the data channels for asinh,
    the nodata value where the mask channel is below 0.5, the mask dropped."""
    if m.nodata is None and m.transform["type"] == "none":
        return value
    data = value
    if m.mask_channel is not None:
        data = g.op("Slice", value, g.i64([0]), g.i64([m.data_channels]), g.i64([1]))
    if m.transform["type"] == "asinh":
        log_scale = g.const(np.float32(math.log(m.transform["scale"])), "float32")
        up = g.op("Exp", g.op("Add", data, log_scale))
        down = g.op("Exp", g.op("Sub", log_scale, data))
        data = g.op("Mul", g.op("Sub", up, down), g.const(0.5, "float32"))
    if m.mask_channel is not None:
        k = m.mask_channel
        mask = g.op("Slice", value, g.i64([k]), g.i64([k + 1]), g.i64([1]))
        void = g.op("Less", mask, g.const(0.5, "float32"))  # (M, 1), broadcast over channels
        data = g.op("Where", void, g.const(m.nodata_value, "float32"), data)
    return data


def _walk(g: _Builder, m: Manifest, level: int, texels: str, inputs: list[Any]) -> str:
    """The walk of format.md from int64 ``texels`` ``(M, n)`` of ``level``: ``(M, C)``."""
    h, dims, z, chans = g.h, m.dims, 1 << m.dims, m.channels
    b = m.base_levels
    shift = max(level - b, 0)
    inputs.append(h.make_tensor_value_info("base", 1, ["texels", chans]))
    if shift == 0:  # a base level: one texel
        return g.op("Gather", "base", g.rowmajor(texels, m.level_shape(level)), axis=0)
    t = g.op("Cast", texels, to=_UINT64)
    root = g.op("Cast", g.op("BitShift", t, g.u64(shift), direction="RIGHT"), to=7)
    flat = g.rowmajor(root, m.level_shape(b))
    value = g.op("Gather", "base", flat, axis=0)
    node = g.op("Add", flat, g.i64(z))
    scales = m.scale_array()
    signs = g.const(_signs(dims, chans), "float32")
    place = g.u64([dims - 1 - i for i in range(dims)])  # axis 0: the high bit of q
    textures = m.coeff_textures
    for tex in textures:
        if tex.levels > 0:
            dtype = _NP_TO_ONNX[np.dtype(m.blobs[tex.blob].dtype).name]
            inputs.append(h.make_tensor_value_info(tex.blob, dtype, ["rows", tex.components]))
    coarse = len(m.level_nodes) - m.fine_levels  # node levels b + coarse ..: 4 bits
    fine = {f.first: f for f in m.fine_textures} if shift > coarse else {}
    for ft in fine.values():
        inputs.append(h.make_tensor_value_info(ft.blob, 2, ["texels", ft.components]))
    if shift > 1:
        inputs.append(h.make_tensor_value_info("children", _UINT32, ["words", 2]))
    count = g.op("Shape", node)
    for lv in range(shift):
        bits = g.op(
            "BitwiseAnd", g.op("BitShift", t, g.u64(shift - 1 - lv), direction="RIGHT"), g.u64(1)
        )
        q = g.op(
            "ReduceSum",
            g.op("Cast", g.op("BitShift", bits, place, direction="LEFT"), to=7),
            g.i64([1]),
            keepdims=0,
        )
        parts = []
        nibble = _fine_rows(g, m, node) if lv >= coarse else None
        for tex in textures:
            scale = scales[lv, tex.first : tex.first + tex.components]
            fine_tex = fine.get(tex.first)
            if nibble is not None and fine_tex is not None and lv - coarse < fine_tex.levels:
                stored = _fine_stored(g, fine_tex.blob, *nibble)
                parts.append(g.op("Mul", stored, g.const(scale, "float32")))
            elif nibble is None and lv < tex.levels:
                stored = g.op("Cast", g.op("Gather", tex.blob, node, axis=0), to=1)
                parts.append(g.op("Mul", stored, g.const(scale, "float32")))
            else:  # this texture stops above the level: zeros (format.md, "Textures")
                shape = g.op("Concat", count, g.i64([tex.components]), axis=0)
                parts.append(
                    g.op("ConstantOfShape", shape, value=h.make_tensor("zero", 1, [1], [0.0]))
                )
        coeffs = g.op("Concat", *parts, axis=1) if len(parts) > 1 else parts[0]
        signed = g.op("Mul", coeffs, g.op("Gather", signs, q, axis=0))
        per_channel = g.op("Reshape", signed, g.i64([-1, chans, z - 1]))
        value = g.op("Add", value, g.op("ReduceSum", per_channel, g.i64([2]), keepdims=0))
        if lv + 1 < shift:
            node = _child(g, m, node, q)
    return value


def _fine_rows(g: _Builder, m: Manifest, node: str) -> tuple[str, str, str]:
    """Where the nodes ``(M,)`` int64 of a fine level lie in a fine texture: the texel
    ``(M,)`` int64 (``j >> 1``, ``j = node - fine_start``), the nibble's shift ``(M, 1)``
    uint8 (0 even row, 4 odd) and ``(M, 1)`` float32 1 for a fine row, 0 for the zero
    group (rows below fine_start, which add 0; its texel is clamped to 0)."""
    j = g.op("Sub", node, g.i64(m.fine_start))
    row = g.op("Cast", g.op("GreaterOrEqual", j, g.i64(0)), to=1)
    j = g.op("Max", j, g.i64(0))
    texel = g.op("Div", j, g.i64(2))
    shift = g.op("Cast", g.op("Mul", g.op("Mod", j, g.i64(2)), g.i64(4)), to=2)
    unsqueeze = lambda v: g.op("Unsqueeze", v, g.i64([1]))  # noqa: E731
    return texel, unsqueeze(shift), unsqueeze(row)


def _fine_stored(g: _Builder, blob: str, texel: str, shift: str, row: str) -> str:
    """The 4-bit coefficients ``(M, components)`` float32 of fine texture ``blob`` at the
    rows of :func:`_fine_rows`: the nibble as two's complement, in [-8, 7]."""
    byte = g.op("Gather", blob, texel, axis=0)  # (M, components) uint8
    low = g.op("BitwiseAnd", g.op("BitShift", byte, shift, direction="RIGHT"), g.const(15, "uint8"))
    v = g.op("Cast", low, to=1)
    signed = g.op(
        "Where",
        g.op("Greater", v, g.const(7.5, "float32")),
        g.op("Sub", v, g.const(16.0, "float32")),
        v,
    )
    return g.op("Mul", signed, row)


def _child(g: _Builder, m: Manifest, node: str, q: str) -> str:
    """The node of child ``q``: first_group + Z * rank(node) + q, or the zero group's q."""
    z = m.zero_nodes
    nu = g.op("Cast", node, to=_UINT32)
    word = g.op(
        "Gather",
        "children",
        g.op("Cast", g.op("BitShift", nu, g.u32(WORD_SHIFT), direction="RIGHT"), to=7),
        axis=0,
    )
    mask = g.op("Gather", word, g.i64(0), axis=1)
    rank = g.op("Gather", word, g.i64(1), axis=1)
    bit = g.op("BitwiseAnd", nu, g.u32(WORD_BITS - 1))
    has = g.op("BitwiseAnd", g.op("BitShift", mask, bit, direction="RIGHT"), g.u32(1))
    below = g.op("Sub", g.op("BitShift", g.u32(1), bit, direction="LEFT"), g.u32(1))
    rank = g.op("Add", rank, g.popcount(g.op("BitwiseAnd", mask, below)))
    first = g.op("Add", g.op("Mul", g.op("Cast", rank, to=7), g.i64(z)), g.i64(m.first_group))
    return g.op("Add", g.op("Mul", first, g.op("Cast", has, to=7)), q)


class OnnxDecoder:
    """Sample a container with onnxruntime on the CPU: ``sample(points, level, filter)``."""

    def __init__(self, container: BlobSource, threads: int | None = None) -> None:
        self.onnx, self.ort = _require()
        self.container = container
        self.manifest = container.manifest
        self.threads = threads
        self._sessions: dict[tuple[int, Filter, str], Any] = {}

    def model(
        self, level: int | None = None, filter: Filter = "nearest", source: str = "points"
    ) -> Any:
        """The ``onnx.ModelProto`` of one level and filter (blobs as graph inputs)."""
        return build_model(self.manifest, self._level(level), filter, source)

    def save(self, path: str | Path, level: int | None = None, filter: Filter = "nearest") -> None:
        """Write a self-contained model: the blobs become initializers (input ``points``)."""
        model = self.model(level, filter)
        feeds = self._feeds(self._level(level))
        graph = model.graph
        keep = [i for i in graph.input if i.name not in feeds]
        graph.initializer.extend(
            self.onnx.numpy_helper.from_array(np.ascontiguousarray(v), k) for k, v in feeds.items()
        )
        del graph.input[:]
        graph.input.extend(keep)
        self.onnx.save(model, str(path))

    def _level(self, level: int | None) -> int:
        m = self.manifest
        level = m.levels if level is None else int(level)
        if not 0 <= level <= m.levels:
            raise ValueError(f"level {level} outside 0..{m.levels}")
        return level

    def _feeds(self, level: int) -> dict[str, NDArray]:
        c, m = self.container, self.manifest
        feeds: dict[str, NDArray] = {
            "base": np.ascontiguousarray(c.base_level(min(level, m.base_levels))).reshape(
                -1, m.channels
            )
        }
        if level > m.base_levels:
            for tex in m.coeff_textures:
                if tex.levels > 0:
                    feeds[tex.blob] = c.blob(tex.blob).reshape(-1, tex.components)
            if level - m.base_levels > 1:
                feeds["children"] = c.blob("children").reshape(-1, 2)
            if level - m.base_levels > len(m.level_nodes) - m.fine_levels:
                for f in m.fine_textures:
                    feeds[f.blob] = c.blob(f.blob).reshape(-1, f.components)
        return feeds

    def _session(self, level: int, filter: Filter, source: str) -> Any:
        key = (level, filter, source)
        if key not in self._sessions:
            options = self.ort.SessionOptions()
            if self.threads:
                options.intra_op_num_threads = self.threads
            model = build_model(self.manifest, level, filter, source)
            self._sessions[key] = self.ort.InferenceSession(
                model.SerializeToString(), options, providers=["CPUExecutionProvider"]
            )
        return self._sessions[key]

    def _run(self, level: int, filter: Filter, source: str, coords: NDArray) -> NDArray[np.float32]:
        session = self._session(level, filter, source)
        feeds = self._feeds(level)
        wanted = {i.name for i in session.get_inputs()}
        feeds = {k: v for k, v in feeds.items() if k in wanted}
        out = np.empty((coords.shape[0], self.manifest.data_channels), np.float32)
        for lo in range(0, coords.shape[0], CHUNK):
            feeds[source] = coords[lo : lo + CHUNK]
            out[lo : lo + CHUNK] = session.run(["values"], feeds)[0]
        return out

    def sample(
        self, points: NDArray[np.floating], level: int | None = None, filter: Filter = "nearest"
    ) -> NDArray[np.float32]:
        """Values at normalized ``points`` ``(m, n)`` (array axis order): ``(m, C)`` float32."""
        if filter not in FILTERS:
            raise ValueError(f"unknown filter {filter!r}")
        pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, self.manifest.dims)
        return self._run(self._level(level), filter, "points", pts)

    def sample_texels(
        self, texels: NDArray[np.integer], level: int | None = None
    ) -> NDArray[np.float32]:
        """Values at integer texel coordinates ``(m, n)`` of ``level`` (clamped): ``(m, C)``."""
        tex = np.ascontiguousarray(texels, dtype=np.int64).reshape(-1, self.manifest.dims)
        return self._run(self._level(level), "nearest", "texels", tex)
