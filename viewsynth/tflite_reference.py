"""A small, slow numpy interpreter of float TFLite graphs: the reference for the converter.

It runs the TFLite graph directly in NHWC with plain numpy, operator by operator, following
the TFLite kernels' definitions (TensorFlow SAME padding, half-pixel bilinear resize,
MediaPipe's ``Convolution2DTransposeBias``). It shares no code with
``viewsynth.tflite_onnx`` (the converter) and does not use onnx or onnxruntime, so an
agreement between the two is evidence that the conversion is right. Only the flatbuffer
reader (the ``tflite`` package) is common to both.

It lives in the package, not only in ``tests/``, because ``freezeframe models install``
verifies every conversion against it on the user's machine; ``tests/tflite_reference.py``
re-exports it for the tests.
"""

from __future__ import annotations

import struct

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view


class ReferenceError(ValueError):
    """The graph uses an operator the reference interpreter does not implement."""


def _pad_same(size: int, k: int, s: int, d: int = 1) -> tuple[int, int]:
    eff = (k - 1) * d + 1
    out = -(-size // s)
    total = max((out - 1) * s + eff - size, 0)
    return total // 2, total - total // 2


def _windows(x: np.ndarray, kh: int, kw: int, sh: int, sw: int, dh: int, dw: int, padding: int, fill=0.0):
    """(N, Ho, Wo, C, kh, kw) windows of an NHWC array; padding 0 = SAME, 1 = VALID (schema enum)."""
    if padding == 0:
        ph = _pad_same(x.shape[1], kh, sh, dh)
        pw = _pad_same(x.shape[2], kw, sw, dw)
        x = np.pad(x, ((0, 0), ph, pw, (0, 0)), constant_values=fill)
    eh, ew = (kh - 1) * dh + 1, (kw - 1) * dw + 1
    win = sliding_window_view(x, (eh, ew), axis=(1, 2))
    return win[:, ::sh, ::sw, :, ::dh, ::dw]


def _act(y: np.ndarray, act: int) -> np.ndarray:
    if act == 0:
        return y
    if act == 1:
        return np.maximum(y, 0)
    if act == 2:
        return np.clip(y, -1, 1)
    if act == 3:
        return np.clip(y, 0, 6)
    raise ReferenceError(f"fused activation {act}")


def _taps(x: np.ndarray, kh: int, kw: int, sh: int, sw: int, dh: int, dw: int, padding: int):
    """The kernel taps of a convolution over an NHWC array: for each (i, j) of the (kh, kw)
    kernel, the (N, Ho, Wo, C) input values that tap multiplies (zero padding; 0 = SAME,
    1 = VALID, schema enum). A sum over taps, one plain array product each: numpy's stacked
    matmul and einsum over window views are 100x slower on these shapes."""
    if padding == 0:
        ph = _pad_same(x.shape[1], kh, sh, dh)
        pw = _pad_same(x.shape[2], kw, sw, dw)
        x = np.pad(x, ((0, 0), ph, pw, (0, 0)))
    ho = (x.shape[1] - (kh - 1) * dh - 1) // sh + 1
    wo = (x.shape[2] - (kw - 1) * dw - 1) // sw + 1
    for i in range(kh):
        for j in range(kw):
            yield i, j, x[:, i * dh: i * dh + (ho - 1) * sh + 1: sh, j * dw: j * dw + (wo - 1) * sw + 1: sw, :]


def conv2d(x, w, b, stride_hw, dilation_hw, padding, act=0):
    """NHWC convolution; w is (O, kh, kw, I)."""
    O, kh, kw, cin = w.shape
    y = None
    for i, j, tap in _taps(x, kh, kw, *stride_hw, *dilation_hw, padding):
        part = np.ascontiguousarray(tap).reshape(-1, cin) @ np.ascontiguousarray(w[:, i, j, :].T)
        y = part if y is None else y + part
    y = y.reshape(tap.shape[:3] + (O,))
    if b is not None:
        y = y + b
    return _act(y.astype(np.float64), act)


def depthwise_conv2d(x, w, b, stride_hw, dilation_hw, padding, multiplier, act=0):
    """NHWC depthwise convolution; w is (1, kh, kw, C * multiplier)."""
    _, kh, kw, cm = w.shape
    if multiplier != 1:
        x = np.repeat(x, multiplier, axis=3)
    y = None
    for i, j, tap in _taps(x, kh, kw, *stride_hw, *dilation_hw, padding):
        part = tap * w[0, i, j, :]
        y = part if y is None else y + part
    if b is not None:
        y = y + b
    return _act(y.astype(np.float64), act)


def average_pool(x, k_hw, s_hw, padding, act=0):
    win = _windows(x, *k_hw, *s_hw, 1, 1, padding)
    ones = np.ones(x.shape[:3] + (1,), np.float64)
    cnt = _windows(ones, *k_hw, *s_hw, 1, 1, padding).sum(axis=(4, 5))
    return _act((win.sum(axis=(4, 5)) / cnt).astype(np.float64), act)


def max_pool(x, k_hw, s_hw, padding, act=0):
    win = _windows(x, *k_hw, *s_hw, 1, 1, padding, fill=-np.inf)
    return _act(win.max(axis=(4, 5)), act)


def resize_bilinear(x, size_hw, align_corners: bool, half_pixel: bool):
    """TFLite RESIZE_BILINEAR (the TensorFlow kernel's coordinate rules)."""
    def axis_coords(n_in, n_out):
        if align_corners and n_out > 1:
            scale = (n_in - 1) / (n_out - 1)
        else:
            scale = n_in / n_out
        o = np.arange(n_out, dtype=np.float64)
        src = (o + 0.5) * scale - 0.5 if half_pixel else o * scale
        lo_f = np.floor(src)
        frac = src - lo_f
        lo = np.clip(lo_f, 0, n_in - 1).astype(int)
        hi = np.clip(np.ceil(src), 0, n_in - 1).astype(int)
        return lo, hi, frac.astype(np.float64)

    y0, y1, fy = axis_coords(x.shape[1], size_hw[0])
    x0, x1, fx = axis_coords(x.shape[2], size_hw[1])
    top = x[:, y0][:, :, x0] * (1 - fx)[None, None, :, None] + x[:, y0][:, :, x1] * fx[None, None, :, None]
    bot = x[:, y1][:, :, x0] * (1 - fx)[None, None, :, None] + x[:, y1][:, :, x1] * fx[None, None, :, None]
    return (top * (1 - fy)[None, :, None, None] + bot * fy[None, :, None, None]).astype(np.float64)


def pad(x, pads):
    """TFLite PAD: zeros around ``x``; pads is (rank, 2) [before, after] per axis, in TFLite layout."""
    pads = np.asarray(pads, dtype=np.int64).reshape(x.ndim, 2)
    if (pads < 0).any():
        raise ReferenceError(f"PAD with negative padding {pads.tolist()}")
    return np.pad(x, [tuple(int(v) for v in row) for row in pads], mode="constant", constant_values=0.0)


def reshape(x, shape):
    """TFLite RESHAPE: the same elements in row-major (NHWC) order under a new shape (one -1 allowed)."""
    return x.reshape(tuple(int(v) for v in shape))


def transpose_conv_bias(x, w, b, stride_hw, padding_c_enum):
    """MediaPipe Convolution2DTransposeBias; w is (O, kh, kw, I); padding 1 = SAME, 2 = VALID (C enum)."""
    n, h, wd, _ = x.shape
    O, kh, kw, _ = w.shape
    sh, sw = stride_hw
    full = np.zeros((n, (h - 1) * sh + kh, (wd - 1) * sw + kw, O), np.float64)
    for i in range(kh):
        for j in range(kw):
            full[:, i:i + (h - 1) * sh + 1:sh, j:j + (wd - 1) * sw + 1:sw, :] += x @ w[:, i, j, :].T
    if padding_c_enum == 1:
        th, tw = max(kh - sh, 0), max(kw - sw, 0)
        full = full[:, th // 2: th // 2 + h * sh, tw // 2: tw // 2 + wd * sw]
    elif padding_c_enum != 2:
        raise ReferenceError(f"Convolution2DTransposeBias padding {padding_c_enum}")
    return full + b


class TFLiteReference:
    """Run a float TFLite model with numpy, computing in float64.

    float64 makes the reference closer to exact arithmetic than either float32 runtime, so a
    difference measures the runtime's rounding, not the reference's.

    Args:
        tflite_bytes: the ``.tflite`` flatbuffer.
    """

    def __init__(self, tflite_bytes: bytes):
        import tflite

        self.t = tflite
        self.m = tflite.Model.GetRootAsModel(bytes(tflite_bytes), 0)
        self.g = self.m.Subgraphs(0)
        names = {v: k for k, v in vars(tflite.BuiltinOperator).items() if not k.startswith("_") and isinstance(v, int)}
        self.codes = []
        for k in range(self.m.OperatorCodesLength()):
            oc = self.m.OperatorCodes(k)
            name = names.get(max(oc.BuiltinCode(), oc.DeprecatedBuiltinCode()), "?")
            if name == "CUSTOM":
                name = "CUSTOM:" + (oc.CustomCode() or b"").decode()
            self.codes.append(name)
        self.input_shapes = [self._shape(i) for i in self.g.InputsAsNumpy()]

    def _shape(self, i):
        return tuple(int(v) for v in self.g.Tensors(i).ShapeAsNumpy())

    def _const(self, i):
        t = self.g.Tensors(i)
        buf = self.m.Buffers(t.Buffer())
        if buf is None or buf.DataLength() == 0:
            return None
        dt = {0: np.float32, 1: np.float16, 2: np.int32, 3: np.uint8, 4: np.int64, 9: np.int8}[t.Type()]
        return np.frombuffer(buf.DataAsNumpy().tobytes(), dtype=dt).reshape(self._shape(i))

    def _opts(self, op, cls):
        o = cls()
        bo = op.BuiltinOptions()
        if bo is not None:
            o.Init(bo.Bytes, bo.Pos)
        return o

    def tensor_names(self) -> list[str]:
        return [self.g.Tensors(i).Name().decode() for i in range(self.g.TensorsLength())]

    def run(self, *inputs: np.ndarray, tensors: tuple[str, ...] = ()) -> list[np.ndarray]:
        """Run the graph on float32 NHWC inputs.

        Returns:
            The graph outputs, then the named intermediate ``tensors``, all in TFLite layout.
        """
        t = self.t
        vals: dict[int, np.ndarray] = {}
        for i, x in zip(self.g.InputsAsNumpy(), inputs):
            x = np.asarray(x, np.float32)
            if x.shape != self._shape(i):
                raise ValueError(f"input shape {x.shape} != model input {self._shape(i)}")
            vals[int(i)] = x.astype(np.float64)

        def get(i):
            if i not in vals:
                c = self._const(i)
                if c is None:
                    raise ReferenceError(f"tensor {i} used before it is computed")
                vals[i] = c.astype(np.float64) if c.dtype.kind == 'f' else c
            return vals[i]

        for k in range(self.g.OperatorsLength()):
            op = self.g.Operators(k)
            kind = self.codes[op.OpcodeIndex()]
            ins = [int(v) for v in op.InputsAsNumpy()]
            out = int(op.OutputsAsNumpy()[0])
            if kind == "DEQUANTIZE":
                y = get(ins[0]).astype(np.float64)
            elif kind == "CONV_2D":
                o = self._opts(op, t.Conv2DOptions)
                b = get(ins[2]) if len(ins) > 2 and ins[2] >= 0 else None
                y = conv2d(get(ins[0]), get(ins[1]), b, (o.StrideH(), o.StrideW()),
                           (o.DilationHFactor() or 1, o.DilationWFactor() or 1), o.Padding(), o.FusedActivationFunction())
            elif kind == "DEPTHWISE_CONV_2D":
                o = self._opts(op, t.DepthwiseConv2DOptions)
                b = get(ins[2]) if len(ins) > 2 and ins[2] >= 0 else None
                y = depthwise_conv2d(get(ins[0]), get(ins[1]), b, (o.StrideH(), o.StrideW()),
                                     (o.DilationHFactor() or 1, o.DilationWFactor() or 1), o.Padding(),
                                     o.DepthMultiplier() or 1, o.FusedActivationFunction())
            elif kind in ("AVERAGE_POOL_2D", "MAX_POOL_2D"):
                o = self._opts(op, t.Pool2DOptions)
                f = average_pool if kind == "AVERAGE_POOL_2D" else max_pool
                y = f(get(ins[0]), (o.FilterHeight(), o.FilterWidth()), (o.StrideH(), o.StrideW()), o.Padding(),
                      o.FusedActivationFunction())
            elif kind == "MEAN":
                o = self._opts(op, t.ReducerOptions)
                axes = tuple(int(a) for a in np.atleast_1d(get(ins[1])))
                y = get(ins[0]).mean(axis=axes, keepdims=bool(o.KeepDims())).astype(np.float64)
            elif kind in ("ADD", "MUL", "SUB"):
                cls = {"ADD": t.AddOptions, "MUL": t.MulOptions, "SUB": t.SubOptions}[kind]
                o = self._opts(op, cls)
                a, b = get(ins[0]), get(ins[1])
                y = _act({"ADD": a + b, "MUL": a * b, "SUB": a - b}[kind], o.FusedActivationFunction())
            elif kind == "RELU":
                y = np.maximum(get(ins[0]), 0)
            elif kind == "RELU6":
                y = np.clip(get(ins[0]), 0, 6)
            elif kind == "LOGISTIC":
                with np.errstate(over="ignore"):
                    y = (1.0 / (1.0 + np.exp(-get(ins[0]).astype(np.float64))))
            elif kind == "HARD_SWISH":
                x = get(ins[0])
                y = x * np.clip(x + 3.0, 0.0, 6.0) / 6.0
            elif kind == "RESIZE_BILINEAR":
                o = self._opts(op, t.ResizeBilinearOptions)
                y = resize_bilinear(get(ins[0]), tuple(int(v) for v in get(ins[1])), o.AlignCorners(), o.HalfPixelCenters())
            elif kind == "CONCATENATION":
                o = self._opts(op, t.ConcatenationOptions)
                y = _act(np.concatenate([get(i) for i in ins], axis=o.Axis()), o.FusedActivationFunction())
            elif kind == "PAD":
                y = pad(get(ins[0]), get(ins[1]))
            elif kind == "RESHAPE":
                # The new shape is the second input when there is one, else the options' new_shape.
                if len(ins) > 1 and ins[1] >= 0:
                    shape = get(ins[1])
                else:
                    shape = self._opts(op, t.ReshapeOptions).NewShapeAsNumpy()
                y = reshape(get(ins[0]), shape)
            elif kind == "CUSTOM:Convolution2DTransposeBias":
                padding, sw, sh = struct.unpack("<iii", op.CustomOptionsAsNumpy().tobytes()[:12])
                y = transpose_conv_bias(get(ins[0]), get(ins[1]), get(ins[2]),
                                        (sh, sw), padding)
            else:
                raise ReferenceError(f"operator {kind} is not implemented in the reference interpreter")
            if tuple(y.shape) != self._shape(out):
                raise ReferenceError(f"operator #{k} {kind}: result {y.shape} != declared {self._shape(out)}")
            vals[out] = y.astype(np.float64)
        names = self.tensor_names()
        extra = [names.index(n) for n in tensors]
        return [vals[int(i)].astype(np.float32) for i in self.g.OutputsAsNumpy()] + [vals[i].astype(np.float32) for i in extra]
