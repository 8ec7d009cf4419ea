"""Convert a float TFLite image model (MediaPipe's selfie segmenter, BlazePose's landmark model) to ONNX.

tf2onnx and tflite2onnx cannot convert MediaPipe's custom ``Convolution2DTransposeBias``
operator, so this is a small converter of our own: it reads the flatbuffer with the
``tflite`` package and writes an ONNX graph with the ``onnx`` package.

Convention:
    TFLite tensors of rank 4 are NHWC; inside the ONNX graph every rank-4 tensor is NCHW
    (what ONNX's Conv, Pool and Resize expect). The graph's inputs and outputs keep the
    TFLite signature (NHWC): one ``Transpose`` after each input and before each output.
    Weights: TFLite CONV_2D is OHWI -> ONNX OIHW; DEPTHWISE_CONV_2D is 1HW(C*m) ->
    ONNX (C*m)1HW with ``group = C``; the custom transpose convolution is OHWI -> ONNX
    ConvTranspose IOHW. ``DEQUANTIZE`` of float16 constants is folded into float32
    initializers.

Supported operators: CONV_2D, DEPTHWISE_CONV_2D, AVERAGE_POOL_2D, MAX_POOL_2D, MEAN,
ADD, MUL, SUB, RELU, RELU6, LOGISTIC, HARD_SWISH, RESIZE_BILINEAR, DEQUANTIZE (float16),
CONCATENATION (channel axis), PAD (zeros), RESHAPE and the custom
``Convolution2DTransposeBias``. Anything else raises ``ConversionError`` naming the operator.
A RESHAPE of a rank-4 tensor reorders it to NHWC first, since TFLite's element order is NHWC.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

OPSET = 17


class ConversionError(ValueError):
    """The TFLite model uses something this converter does not handle."""


@dataclass
class ConversionReport:
    """What was converted: operator counts and the model's signature."""

    op_counts: dict[str, int]
    input_shapes: list[list[int]]
    output_shapes: list[list[int]]


# TFLite schema enums (tflite/schema.fbs).
_PAD_SAME, _PAD_VALID = 0, 1
_ACT_NONE, _ACT_RELU, _ACT_RELU_N1_TO_1, _ACT_RELU6 = 0, 1, 2, 3
# The custom op's options are MediaPipe's TfLiteTransposeConvParams, whose padding is the
# *C API* enum: 0 unknown, 1 same, 2 valid (not the schema enum above).
_C_PAD_SAME, _C_PAD_VALID = 1, 2


def _builtin_names() -> dict[int, str]:
    import tflite

    return {v: k for k, v in vars(tflite.BuiltinOperator).items() if not k.startswith("_") and isinstance(v, int)}


def _tensor_type_names() -> dict[int, str]:
    import tflite

    return {v: k for k, v in vars(tflite.TensorType).items() if not k.startswith("_") and isinstance(v, int)}


def _same_pads(in_size: int, k: int, stride: int, dilation: int) -> tuple[int, int]:
    """TensorFlow SAME padding (extra pixel at the end) for one spatial axis."""
    eff = (k - 1) * dilation + 1
    out = -(-in_size // stride)
    total = max((out - 1) * stride + eff - in_size, 0)
    return total // 2, total - total // 2


class _Converter:
    def __init__(self, buf: bytes, extra_outputs: tuple[str, ...] = (), outputs: tuple[str, ...] | None = None):
        self.extra_outputs = tuple(extra_outputs)
        self.outputs = None if outputs is None else tuple(outputs)
        import onnx  # noqa: F401  (fail early with ImportError if missing)
        import tflite

        self.tfl = tflite
        try:
            self.model = tflite.Model.GetRootAsModel(buf, 0)
            if self.model.SubgraphsLength() != 1:
                raise ConversionError(f"expected one subgraph, found {self.model.SubgraphsLength()}")
            self.g = self.model.Subgraphs(0)
        except (IndexError, struct.error) as exc:
            raise ConversionError(f"not a TFLite flatbuffer ({exc})") from exc
        self.builtin = _builtin_names()
        self.ttype = _tensor_type_names()
        self.nodes = []
        self.initializers = []
        self.consts: dict[int, np.ndarray] = {}  # tflite tensor index -> constant (tflite layout)
        self.names: dict[int, str] = {}  # tflite tensor index -> ONNX value name
        self.counter = 0
        self.op_counts: dict[str, int] = {}

    # --- helpers -------------------------------------------------------------------------
    def shape(self, i: int) -> list[int]:
        t = self.g.Tensors(i)
        return [int(v) for v in t.ShapeAsNumpy()] if t.ShapeLength() else []

    def fresh(self, base: str) -> str:
        self.counter += 1
        return f"{base}__{self.counter}"

    def tensor_name(self, i: int) -> str:
        return self.g.Tensors(i).Name().decode() or f"t{i}"

    def buffer_array(self, i: int) -> np.ndarray | None:
        t = self.g.Tensors(i)
        b = self.model.Buffers(t.Buffer())
        if b is None or b.DataLength() == 0:
            return None
        dtypes = {"FLOAT32": np.float32, "FLOAT16": np.float16, "INT32": np.int32, "INT64": np.int64,
                  "UINT8": np.uint8, "INT8": np.int8}
        tname = self.ttype.get(t.Type(), str(t.Type()))
        if tname not in dtypes:
            raise ConversionError(f"constant tensor {self.tensor_name(i)!r} has unsupported type {tname}")
        return np.frombuffer(b.DataAsNumpy().tobytes(), dtype=dtypes[tname]).reshape(self.shape(i))

    def const(self, i: int) -> np.ndarray:
        if i in self.consts:
            return self.consts[i]
        arr = self.buffer_array(i)
        if arr is None:
            raise ConversionError(f"tensor {self.tensor_name(i)!r} is expected to be a constant")
        self.consts[i] = arr
        return arr

    def add_init(self, base: str, arr: np.ndarray) -> str:
        from onnx import numpy_helper

        name = self.fresh(base)
        self.initializers.append(numpy_helper.from_array(np.ascontiguousarray(arr), name))
        return name

    def node(self, op: str, inputs: list[str], base: str, **attrs) -> str:
        from onnx import helper

        out = self.fresh(base)
        self.nodes.append(helper.make_node(op, inputs, [out], name=out, **attrs))
        return out

    def value(self, i: int) -> str:
        """The ONNX name of a tflite tensor; constants become NCHW-layout initializers."""
        if i in self.names:
            return self.names[i]
        arr = self.const(i)
        if arr.ndim == 4:
            arr = arr.transpose(0, 3, 1, 2)
        name = self.add_init(self.tensor_name(i), arr.astype(np.float32) if arr.dtype == np.float16 else arr)
        self.names[i] = name
        return name

    def activation(self, name: str, act: int, base: str) -> str:
        if act == _ACT_NONE:
            return name
        if act == _ACT_RELU:
            return self.node("Relu", [name], base + "_relu")
        if act == _ACT_RELU6:
            return self.node("Clip", [name, self.add_init("zero", np.array(0, np.float32)),
                                      self.add_init("six", np.array(6, np.float32))], base + "_relu6")
        if act == _ACT_RELU_N1_TO_1:
            return self.node("Clip", [name, self.add_init("m1", np.array(-1, np.float32)),
                                      self.add_init("p1", np.array(1, np.float32))], base + "_relu1")
        raise ConversionError(f"fused activation {act} is not supported")

    def options(self, op, cls):
        bo = op.BuiltinOptions()
        o = cls()
        if bo is not None:
            o.Init(bo.Bytes, bo.Pos)
        return o

    # --- operators -----------------------------------------------------------------------
    def conv_pads(self, in_hw, k_hw, s_hw, d_hw, padding) -> list[int]:
        if padding == _PAD_VALID:
            return [0, 0, 0, 0]
        (t, b), (l, r) = (_same_pads(in_hw[0], k_hw[0], s_hw[0], d_hw[0]),
                          _same_pads(in_hw[1], k_hw[1], s_hw[1], d_hw[1]))
        return [t, l, b, r]

    def op_conv(self, op, ins, out_i, depthwise: bool):
        tfl = self.tfl
        o = self.options(op, tfl.DepthwiseConv2DOptions if depthwise else tfl.Conv2DOptions)
        w = self.const(ins[1]).astype(np.float32)
        x_shape = self.shape(ins[0])
        s_hw = (o.StrideH(), o.StrideW())
        d_hw = (o.DilationHFactor() or 1, o.DilationWFactor() or 1)
        if depthwise:
            c_in = x_shape[3]
            w_onnx = w.transpose(3, 0, 1, 2)  # (1, kh, kw, C*m) -> (C*m, 1, kh, kw)
            group = c_in
        else:
            w_onnx = w.transpose(0, 3, 1, 2)  # OHWI -> OIHW
            group = 1
        k_hw = w_onnx.shape[2:]
        pads = self.conv_pads(x_shape[1:3], k_hw, s_hw, d_hw, o.Padding())
        inputs = [self.value(ins[0]), self.add_init(self.tensor_name(ins[1]), w_onnx)]
        if len(ins) > 2 and ins[2] >= 0:
            inputs.append(self.add_init(self.tensor_name(ins[2]), self.const(ins[2]).astype(np.float32)))
        y = self.node("Conv", inputs, self.tensor_name(out_i), kernel_shape=list(k_hw), strides=list(s_hw),
                      dilations=list(d_hw), pads=pads, group=group)
        return self.activation(y, o.FusedActivationFunction(), self.tensor_name(out_i))

    def op_pool(self, op, ins, out_i, kind: str):
        o = self.options(op, self.tfl.Pool2DOptions)
        x_shape = self.shape(ins[0])
        k_hw = (o.FilterHeight(), o.FilterWidth())
        s_hw = (o.StrideH(), o.StrideW())
        pads = self.conv_pads(x_shape[1:3], k_hw, s_hw, (1, 1), o.Padding())
        # TFLite's SAME average pool divides by the count of real pixels: count_include_pad=0.
        y = self.node(kind, [self.value(ins[0])], self.tensor_name(out_i), kernel_shape=list(k_hw),
                      strides=list(s_hw), pads=pads)
        return self.activation(y, o.FusedActivationFunction(), self.tensor_name(out_i))

    def op_mean(self, op, ins, out_i):
        o = self.options(op, self.tfl.ReducerOptions)
        axes = [int(a) for a in np.atleast_1d(self.const(ins[1]))]
        rank = len(self.shape(ins[0]))
        if rank == 4:
            nhwc_to_nchw = {0: 0, 1: 2, 2: 3, 3: 1}
            axes = [nhwc_to_nchw[a % 4] for a in axes]
            if not o.KeepDims():
                raise ConversionError("MEAN without keep_dims on a 4-D tensor is not supported")
        return self.node("ReduceMean", [self.value(ins[0])], self.tensor_name(out_i), axes=sorted(axes),
                         keepdims=int(o.KeepDims()))

    def op_binary(self, op, ins, out_i, onnx_op: str, opt_cls):
        o = self.options(op, opt_cls)
        a, b = ins[0], ins[1]
        ranks = [len(self.shape(a)), len(self.shape(b))]
        if 4 in ranks and min(ranks) not in (0, 4):
            # A lower-rank operand broadcasts against NHWC's last (channel) axis.
            low = a if ranks[0] < 4 else b
            arr = self.const(low).astype(np.float32).reshape(-1, 1, 1)
            name_low = self.add_init(self.tensor_name(low), arr)
            names = [name_low, self.value(b)] if low == a else [self.value(a), name_low]
        else:
            names = [self.value(a), self.value(b)]
        y = self.node(onnx_op, names, self.tensor_name(out_i))
        return self.activation(y, o.FusedActivationFunction(), self.tensor_name(out_i))

    def op_resize(self, op, ins, out_i):
        o = self.options(op, self.tfl.ResizeBilinearOptions)
        size_hw = [int(v) for v in self.const(ins[1])]
        c = self.shape(ins[0])[3]
        if o.AlignCorners():
            mode = "align_corners"
        elif o.HalfPixelCenters():
            mode = "half_pixel"
        else:
            mode = "asymmetric"
        sizes = self.add_init("sizes", np.array([1, c, *size_hw], np.int64))
        return self.node("Resize", [self.value(ins[0]), "", "", sizes], self.tensor_name(out_i), mode="linear",
                         coordinate_transformation_mode=mode)

    def op_concat(self, op, ins, out_i):
        o = self.options(op, self.tfl.ConcatenationOptions)
        rank = len(self.shape(ins[0]))
        axis = o.Axis() % rank
        if rank == 4:
            axis = {0: 0, 1: 2, 2: 3, 3: 1}[axis]
        y = self.node("Concat", [self.value(i) for i in ins], self.tensor_name(out_i), axis=axis)
        return self.activation(y, o.FusedActivationFunction(), self.tensor_name(out_i))

    def op_pad(self, op, ins, out_i):
        pads = np.asarray(self.const(ins[1]), np.int64).reshape(-1, 2)  # (rank, 2) before/after, TFLite layout
        if (pads < 0).any():
            raise ConversionError(f"PAD with negative padding {pads.tolist()} is not supported")
        if len(pads) == 4:
            pads = pads[[0, 3, 1, 2]]  # NHWC -> NCHW axes
        onnx_pads = self.add_init("pads", np.concatenate([pads[:, 0], pads[:, 1]]))  # ONNX: all begins, then all ends
        return self.node("Pad", [self.value(ins[0]), onnx_pads], self.tensor_name(out_i), mode="constant")

    def op_reshape(self, op, ins, out_i):
        # TFLite reshapes the NHWC element order: a rank-4 input goes back to NHWC first, and a
        # rank-4 result comes back to NCHW. The declared output shape is the target (no -1 left).
        x = self.value(ins[0])
        if len(self.shape(ins[0])) == 4:
            x = self.node("Transpose", [x], self.tensor_name(out_i) + "_nhwc", perm=[0, 2, 3, 1])
        out_shape = self.shape(out_i)
        y = self.node("Reshape", [x, self.add_init("shape", np.array(out_shape, np.int64))], self.tensor_name(out_i))
        if len(out_shape) == 4:
            y = self.node("Transpose", [y], self.tensor_name(out_i) + "_nchw", perm=[0, 3, 1, 2])
        return y

    def op_transpose_conv_bias(self, op, ins, out_i):
        raw = op.CustomOptionsAsNumpy().tobytes() if op.CustomOptionsLength() else b""
        if len(raw) < 12:
            raise ConversionError(f"Convolution2DTransposeBias: custom options are {len(raw)} bytes, expected 12 (<iii)")
        padding, stride_w, stride_h = struct.unpack("<iii", raw[:12])
        w = self.const(ins[1]).astype(np.float32)  # (O, kh, kw, I)
        w_onnx = w.transpose(3, 0, 1, 2)  # -> (I, O, kh, kw)
        kh, kw = w.shape[1:3]
        in_hw = self.shape(ins[0])[1:3]
        out_hw = self.shape(out_i)[1:3]
        if padding == _C_PAD_VALID:
            pads = [0, 0, 0, 0]
        elif padding == _C_PAD_SAME:
            # Output = input * stride; remove the surplus (k - s) symmetrically, extra at the end.
            pads = []
            for k, s in ((kh, stride_h), (kw, stride_w)):
                total = max(k - s, 0)
                pads.append((total // 2, total - total // 2))
            pads = [pads[0][0], pads[1][0], pads[0][1], pads[1][1]]
        else:
            raise ConversionError(f"Convolution2DTransposeBias: unknown padding {padding}")
        expect = [(in_hw[0] - 1) * stride_h + kh - pads[0] - pads[2], (in_hw[1] - 1) * stride_w + kw - pads[1] - pads[3]]
        if expect != out_hw:
            raise ConversionError(f"Convolution2DTransposeBias: computed output {expect} != declared {out_hw}")
        inputs = [self.value(ins[0]), self.add_init(self.tensor_name(ins[1]), w_onnx),
                  self.add_init(self.tensor_name(ins[2]), self.const(ins[2]).astype(np.float32))]
        return self.node("ConvTranspose", inputs, self.tensor_name(out_i), kernel_shape=[kh, kw],
                         strides=[stride_h, stride_w], pads=pads)

    # --- the graph -----------------------------------------------------------------------
    def convert(self):
        import onnx
        from onnx import TensorProto, helper

        tfl = self.tfl
        g = self.g
        graph_inputs, graph_outputs = [], []
        for i in g.InputsAsNumpy():
            shp = self.shape(i)
            name = self.tensor_name(i)
            graph_inputs.append(helper.make_tensor_value_info(name, TensorProto.FLOAT, shp))
            self.names[i] = self.node("Transpose", [name], name + "_nchw", perm=[0, 3, 1, 2]) if len(shp) == 4 else name

        codes = []
        for k in range(self.model.OperatorCodesLength()):
            oc = self.model.OperatorCodes(k)
            code = max(oc.BuiltinCode(), oc.DeprecatedBuiltinCode())
            name = self.builtin.get(code, str(code))
            if name == "CUSTOM":
                name = "CUSTOM:" + (oc.CustomCode() or b"").decode()
            codes.append(name)

        by_name = {self.tensor_name(i): i for i in range(g.TensorsLength())}
        tflite_outs = [int(i) for i in g.OutputsAsNumpy()]
        if self.outputs is None:
            kept = tflite_outs
        else:
            unknown = [n for n in self.outputs if by_name.get(n) not in tflite_outs]
            if unknown or not self.outputs:
                raise ConversionError(f"outputs {unknown or '()'} are not among the graph's outputs "
                                      f"{[self.tensor_name(i) for i in tflite_outs]}")
            kept = [by_name[n] for n in self.outputs]
        unknown = [n for n in self.extra_outputs if n not in by_name]
        if unknown:
            raise ConversionError(f"extra outputs {unknown} are not tensors of the graph")
        out_ids = kept + [by_name[n] for n in self.extra_outputs]
        # Only the operators the kept outputs depend on are converted (a backward pass over the
        # topologically ordered operator list).
        needed, wanted = set(), set(out_ids)
        for k in reversed(range(g.OperatorsLength())):
            op = g.Operators(k)
            if wanted.intersection(int(v) for v in op.OutputsAsNumpy()):
                needed.add(k)
                wanted.update(int(v) for v in op.InputsAsNumpy() if v >= 0)

        for k in range(g.OperatorsLength()):
            if k not in needed:
                continue
            op = g.Operators(k)
            kind = codes[op.OpcodeIndex()]
            self.op_counts[kind] = self.op_counts.get(kind, 0) + 1
            ins = [int(v) for v in op.InputsAsNumpy()]
            outs = [int(v) for v in op.OutputsAsNumpy()]
            if len(outs) != 1:
                raise ConversionError(f"operator {k} ({kind}) has {len(outs)} outputs; only 1 is supported")
            out = outs[0]
            if kind == "DEQUANTIZE":
                src = self.const(ins[0])
                if src.dtype != np.float16:
                    raise ConversionError(f"DEQUANTIZE of {src.dtype} (quantised integers) is not supported, only float16")
                self.consts[out] = src.astype(np.float32)
                continue
            if kind == "CONV_2D":
                y = self.op_conv(op, ins, out, depthwise=False)
            elif kind == "DEPTHWISE_CONV_2D":
                y = self.op_conv(op, ins, out, depthwise=True)
            elif kind == "AVERAGE_POOL_2D":
                y = self.op_pool(op, ins, out, "AveragePool")
            elif kind == "MAX_POOL_2D":
                y = self.op_pool(op, ins, out, "MaxPool")
            elif kind == "MEAN":
                y = self.op_mean(op, ins, out)
            elif kind == "ADD":
                y = self.op_binary(op, ins, out, "Add", tfl.AddOptions)
            elif kind == "MUL":
                y = self.op_binary(op, ins, out, "Mul", tfl.MulOptions)
            elif kind == "SUB":
                y = self.op_binary(op, ins, out, "Sub", tfl.SubOptions)
            elif kind == "RELU":
                y = self.node("Relu", [self.value(ins[0])], self.tensor_name(out))
            elif kind == "RELU6":
                y = self.activation(self.value(ins[0]), _ACT_RELU6, self.tensor_name(out))
            elif kind == "LOGISTIC":
                y = self.node("Sigmoid", [self.value(ins[0])], self.tensor_name(out))
            elif kind == "HARD_SWISH":
                y = self.node("HardSwish", [self.value(ins[0])], self.tensor_name(out))
            elif kind == "RESIZE_BILINEAR":
                y = self.op_resize(op, ins, out)
            elif kind == "CONCATENATION":
                y = self.op_concat(op, ins, out)
            elif kind == "PAD":
                y = self.op_pad(op, ins, out)
            elif kind == "RESHAPE":
                y = self.op_reshape(op, ins, out)
            elif kind == "CUSTOM:Convolution2DTransposeBias":
                y = self.op_transpose_conv_bias(op, ins, out)
            else:
                raise ConversionError(f"operator {kind} (operator #{k}) is not supported by viewsynth.tflite_onnx")
            self.names[out] = y

        missing = [n for n in self.extra_outputs if by_name[n] not in self.names]
        if missing:
            raise ConversionError(f"extra outputs {missing} are not computed tensors of the graph")
        for i in out_ids:
            shp = self.shape(i)
            name = self.tensor_name(i)
            src = self.names[i]
            if len(shp) == 4:
                self.nodes.append(helper.make_node("Transpose", [src], [name], name=name + "_nhwc", perm=[0, 2, 3, 1]))
            else:
                self.nodes.append(helper.make_node("Identity", [src], [name], name=name + "_id"))
            graph_outputs.append(helper.make_tensor_value_info(name, TensorProto.FLOAT, shp))

        graph = helper.make_graph(self.nodes, "tflite_converted", graph_inputs, graph_outputs, self.initializers)
        model = helper.make_model(graph, producer_name="freezeframe.viewsynth.tflite_onnx",
                                  opset_imports=[helper.make_opsetid("", OPSET)])
        model.ir_version = 8
        onnx.checker.check_model(model)
        inferred = onnx.shape_inference.infer_shapes(model, strict_mode=True)
        for vi in inferred.graph.output:
            dims = [d.dim_value for d in vi.type.tensor_type.shape.dim]
            want = next(self.shape(i) for i in out_ids if self.tensor_name(i) == vi.name)
            if dims != want:
                raise ConversionError(f"output {vi.name}: ONNX shape {dims} != TFLite shape {want}")
        report = ConversionReport(
            op_counts=dict(self.op_counts),
            input_shapes=[self.shape(i) for i in g.InputsAsNumpy()],
            output_shapes=[self.shape(i) for i in kept],
        )
        return model, report


def convert_tflite(tflite_bytes: bytes, extra_outputs: tuple[str, ...] = (), outputs: tuple[str, ...] | None = None):
    """Convert a float TFLite model to an ONNX ``ModelProto``.

    Args:
        tflite_bytes: the ``.tflite`` flatbuffer.
        extra_outputs: names of intermediate TFLite tensors to expose as extra graph outputs
            (in TFLite layout), for checking the conversion layer by layer.
        outputs: names of the TFLite graph outputs to keep, in this order (default: all, in the
            graph's order); operators that feed none of the kept and extra outputs are left out
            (the pose model's landmark heads when only its mask is wanted).

    Returns:
        (onnx.ModelProto, ConversionReport). Inputs and outputs keep TFLite's names, shapes
        and NHWC layout.

    Raises:
        ConversionError: unsupported operator, quantised integer weights, or a shape mismatch.
    """
    return _Converter(bytes(tflite_bytes), extra_outputs, outputs).convert()
