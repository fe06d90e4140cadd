"""Convert the MediaPipe hand models from TFLite flatbuffers to ONNX, op by op.

General converters did not handle both models (``tflite2onnx`` fails on the palm detector; ``tf2onnx`` needs
all of TensorFlow at set-up time), while the two models use only a dozen float ops. This module reads the
flatbuffer with the ``tflite`` schema package and writes one ONNX node (or a few) per TFLite op:

* TFLite is NHWC, ONNX convolutions are NCHW: every 4-D activation is kept NCHW inside the ONNX graph, the
  input gets one transpose at the start, and tensors leaving the 4-D world (``RESHAPE``,
  ``FULLY_CONNECTED``) are transposed back to NHWC first, so flattening orders match TFLite exactly.
* ``DEQUANTIZE`` of float16 weights is folded into float32 initialisers.
* ``SAME`` padding is written as explicit TensorFlow pads (the extra pixel at the end).
* The batch axis is made dynamic (``N``) so that a batcher can stack crops; reshapes keep it with ``0``.

Anything outside the supported set raises :class:`UnsupportedTfliteError` naming the op, rather than
producing a silently different graph. Fidelity is checked against the TFLite interpreter by
:mod:`model_export.rgb.convert`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import onnx
import tflite
from onnx import TensorProto, helper, numpy_helper

OPSET = 17

# TFLite TensorType -> numpy
_DTYPES = {0: np.float32, 1: np.float16, 2: np.int32, 3: np.uint8, 4: np.int64, 9: np.int8}
# NHWC axis -> NCHW axis
_NHWC_TO_NCHW_AXIS = {0: 0, 1: 2, 2: 3, 3: 1}


class UnsupportedTfliteError(RuntimeError):
    """The TFLite model uses an op or option this converter does not translate."""


@dataclass
class _Tensor:
    name: str
    shape: tuple[int, ...]
    dtype: type
    const: np.ndarray | None


class _Converter:
    def __init__(self, data: bytes) -> None:
        self.model = tflite.Model.GetRootAsModel(data, 0)
        if self.model.SubgraphsLength() != 1:
            raise UnsupportedTfliteError(f"expected one subgraph, found {self.model.SubgraphsLength()}")
        self.graph = self.model.Subgraphs(0)
        self.tensors = [self._read_tensor(i) for i in range(self.graph.TensorsLength())]
        self.nchw: set[int] = set()  # activation tensors held NCHW in the ONNX graph
        self.nodes: list[onnx.NodeProto] = []
        self.initializers: list[onnx.TensorProto] = []
        self._uid = 0
        self.opcodes = []
        for i in range(self.model.OperatorCodesLength()):
            oc = self.model.OperatorCodes(i)
            code = max(oc.BuiltinCode(), oc.DeprecatedBuiltinCode())
            self.opcodes.append(tflite.opcode2name(code))

    # -- tensors ---------------------------------------------------------------------------------------
    def _read_tensor(self, i: int) -> _Tensor:
        t = self.graph.Tensors(i)
        shape = tuple(int(s) for s in t.ShapeAsNumpy()) if t.ShapeLength() else ()
        dtype = _DTYPES.get(t.Type())
        if dtype is None:
            raise UnsupportedTfliteError(f"tensor {t.Name()!r} has unsupported TFLite type {t.Type()}")
        q = t.Quantization()
        if q is not None and q.ScaleLength() > 0 and dtype in (np.int8, np.uint8):
            raise UnsupportedTfliteError(f"tensor {t.Name()!r} is integer-quantized; only float models are supported")
        const = None
        buf = self.model.Buffers(t.Buffer())
        if buf is not None and buf.DataLength() > 0:
            values = np.frombuffer(buf.DataAsNumpy().tobytes(), dtype=dtype)
            sparsity = t.Sparsity()
            const = _densify(values, sparsity, shape) if sparsity is not None else values.reshape(shape).copy()
        return _Tensor(name=f"t{i}", shape=shape, dtype=dtype, const=const)

    def _fresh(self, stem: str) -> str:
        self._uid += 1
        return f"{stem}_{self._uid}"

    def _init(self, value: np.ndarray, stem: str) -> str:
        name = self._fresh(stem)
        self.initializers.append(numpy_helper.from_array(np.ascontiguousarray(value), name))
        return name

    def _value(self, i: int) -> str:
        """ONNX name of tensor ``i`` as it is laid out in the ONNX graph (constants become initialisers)."""
        t = self.tensors[i]
        if t.const is not None:
            value = t.const.astype(np.float32) if t.dtype == np.float16 else t.const
            if value.ndim == 4:
                value = value.transpose(0, 3, 1, 2)
                self.nchw.add(i)
            return self._init(value, "c")
        return t.name

    def _nhwc(self, i: int) -> str:
        """Tensor ``i`` in TFLite's own layout (transposing back from NCHW if needed)."""
        name = self._value(i)
        if i in self.nchw:
            out = self._fresh("nhwc")
            self.nodes.append(helper.make_node("Transpose", [name], [out], perm=[0, 2, 3, 1]))
            return out
        return name

    # -- ops -------------------------------------------------------------------------------------------
    def _activation(self, fused: int, src: str, dst: str) -> None:
        if fused == 0:
            self.nodes.append(helper.make_node("Identity", [src], [dst]))
        elif fused == 1:
            self.nodes.append(helper.make_node("Relu", [src], [dst]))
        elif fused in (2, 3):
            lo, hi = (-1.0, 1.0) if fused == 2 else (0.0, 6.0)
            self.nodes.append(
                helper.make_node(
                    "Clip", [src, self._init(np.float32(lo), "lo"), self._init(np.float32(hi), "hi")], [dst]
                )
            )
        elif fused == 4:
            self.nodes.append(helper.make_node("Tanh", [src], [dst]))
        else:
            raise UnsupportedTfliteError(f"fused activation {fused} is not supported")

    @staticmethod
    def _same_pads(
        in_hw: tuple[int, int], kernel: tuple[int, int], stride: tuple[int, int], dilation=(1, 1)
    ) -> list[int]:
        """TensorFlow SAME padding as ONNX pads ``[top, left, bottom, right]`` (extra pixel at the end)."""
        begin, end = [], []
        for size, k, s, d in zip(in_hw, kernel, stride, dilation, strict=True):
            out = -(-size // s)
            total = max((out - 1) * s + (k - 1) * d + 1 - size, 0)
            begin.append(total // 2)
            end.append(total - total // 2)
        return begin + end

    def _options(self, op, cls):
        table = op.BuiltinOptions()
        opts = cls()
        if table is not None:
            opts.Init(table.Bytes, table.Pos)
        return opts

    def _conv(self, op, depthwise: bool) -> None:
        x, w, b = (op.Inputs(k) for k in range(3))
        out = op.Outputs(0)
        opts = self._options(op, tflite.DepthwiseConv2DOptions if depthwise else tflite.Conv2DOptions)
        weight = self.tensors[w].const
        if weight is None:
            raise UnsupportedTfliteError("convolution weights must be constant")
        weight = weight.astype(np.float32)
        kh, kw = weight.shape[1:3]
        in_shape = self.tensors[x].shape
        if depthwise:
            channels = in_shape[3]
            w_onnx = weight.transpose(3, 0, 1, 2)  # [1, KH, KW, C*M] -> [C*M, 1, KH, KW]
            group = channels
        else:
            w_onnx = weight.transpose(0, 3, 1, 2)  # [O, KH, KW, I] -> [O, I, KH, KW]
            group = 1
        stride = (opts.StrideH(), opts.StrideW())
        dilation = (max(opts.DilationHFactor(), 1), max(opts.DilationWFactor(), 1))
        pads = self._same_pads(in_shape[1:3], (kh, kw), stride, dilation) if opts.Padding() == 0 else [0, 0, 0, 0]
        inputs = [self._value(x), self._init(w_onnx, "w")]
        if b >= 0:
            inputs.append(self._init(self.tensors[b].const.astype(np.float32), "b"))
        raw = self._fresh("conv")
        self.nodes.append(
            helper.make_node(
                "Conv",
                inputs,
                [raw],
                kernel_shape=[kh, kw],
                strides=list(stride),
                dilations=list(dilation),
                pads=pads,
                group=group,
            )
        )
        self._activation(opts.FusedActivationFunction(), raw, self.tensors[out].name)
        self.nchw.add(out)

    def _broadcast_operand(self, i: int, like_nchw: bool) -> str:
        """A constant operand of an elementwise op, reshaped to broadcast against an NCHW activation."""
        t = self.tensors[i]
        if t.const is None or not like_nchw:
            return self._value(i)
        value = t.const.astype(np.float32)
        if value.ndim == 4:
            value = value.transpose(0, 3, 1, 2)
        elif value.ndim in (1, 2, 3):
            # NHWC trailing-axis broadcast: [..., C] -> [C, 1, 1] (or [C, H, W] for full spatial constants)
            value = value.reshape((1,) * (3 - value.ndim) + value.shape) if value.ndim < 3 else value
            value = value.transpose(2, 0, 1)
        return self._init(value, "k")

    def _elementwise(self, op, onnx_op: str, options_cls) -> None:
        a, b = op.Inputs(0), op.Inputs(1)
        out = op.Outputs(0)
        nchw = a in self.nchw or b in self.nchw or len(self.tensors[out].shape) == 4
        names = [
            self._broadcast_operand(i, nchw) if self.tensors[i].const is not None else self._value(i) for i in (a, b)
        ]
        raw = self._fresh(onnx_op.lower())
        self.nodes.append(helper.make_node(onnx_op, names, [raw]))
        fused = self._options(op, options_cls).FusedActivationFunction() if options_cls else 0
        self._activation(fused, raw, self.tensors[out].name)
        if nchw:
            self.nchw.add(out)

    def _prelu(self, op) -> None:
        x, alpha = op.Inputs(0), op.Inputs(1)
        out = op.Outputs(0)
        slope = self._broadcast_operand(alpha, x in self.nchw)
        # max(x, 0) + slope * min(x, 0), PRelu to the bit: onnxruntime's PRelu with a per-channel slope took a
        # third of the palm detector's time (one thread); these four ops take a fifth, and the detector a fifth less.
        src, zero = self._value(x), self._init(np.float32(0.0), "zero")
        pos, neg, scaled = self._fresh("pos"), self._fresh("neg"), self._fresh("neg_scaled")
        self.nodes += [
            helper.make_node("Max", [src, zero], [pos]),
            helper.make_node("Min", [src, zero], [neg]),
            helper.make_node("Mul", [neg, slope], [scaled]),
            helper.make_node("Add", [pos, scaled], [self.tensors[out].name]),
        ]
        if x in self.nchw:
            self.nchw.add(out)

    def _max_pool(self, op) -> None:
        x, out = op.Inputs(0), op.Outputs(0)
        opts = self._options(op, tflite.Pool2DOptions)
        kernel = (opts.FilterHeight(), opts.FilterWidth())
        stride = (opts.StrideH(), opts.StrideW())
        pads = self._same_pads(self.tensors[x].shape[1:3], kernel, stride) if opts.Padding() == 0 else [0, 0, 0, 0]
        raw = self._fresh("pool")
        self.nodes.append(
            helper.make_node(
                "MaxPool", [self._value(x)], [raw], kernel_shape=list(kernel), strides=list(stride), pads=pads
            )
        )
        self._activation(opts.FusedActivationFunction(), raw, self.tensors[out].name)
        self.nchw.add(out)

    def _pad(self, op) -> None:
        x, p = op.Inputs(0), op.Inputs(1)
        out = op.Outputs(0)
        paddings = self.tensors[p].const
        if paddings is None:
            raise UnsupportedTfliteError("PAD needs constant paddings")
        paddings = paddings.astype(np.int64)
        if x in self.nchw:
            order = [0, 3, 1, 2]
            paddings = paddings[order]
        pads = np.concatenate([paddings[:, 0], paddings[:, 1]])
        self.nodes.append(helper.make_node("Pad", [self._value(x), self._init(pads, "pads")], [self.tensors[out].name]))
        if x in self.nchw:
            self.nchw.add(out)

    def _resize_bilinear(self, op) -> None:
        x, s = op.Inputs(0), op.Inputs(1)
        out = op.Outputs(0)
        opts = self._options(op, tflite.ResizeBilinearOptions)
        size = self.tensors[s].const
        in_hw = self.tensors[x].shape[1:3]
        scales = np.array([1.0, 1.0, size[0] / in_hw[0], size[1] / in_hw[1]], dtype=np.float32)
        if opts.AlignCorners():
            mode = "align_corners"
        elif opts.HalfPixelCenters():
            mode = "half_pixel"
        else:
            mode = "asymmetric"
        if not opts.AlignCorners() and (size[0] % in_hw[0] or size[1] % in_hw[1]):
            raise UnsupportedTfliteError("RESIZE_BILINEAR with a non-integer scale is not supported")
        self.nodes.append(
            helper.make_node(
                "Resize",
                [self._value(x), "", self._init(scales, "scales")],
                [self.tensors[out].name],
                mode="linear",
                coordinate_transformation_mode=mode,
            )
        )
        self.nchw.add(out)

    def _reshape(self, op) -> None:
        x, out = op.Inputs(0), op.Outputs(0)
        shape = np.array(self.tensors[out].shape, dtype=np.int64)
        shape[0] = 0  # keep the (dynamic) batch axis
        self.nodes.append(
            helper.make_node("Reshape", [self._nhwc(x), self._init(shape, "shape")], [self.tensors[out].name])
        )

    def _concat(self, op) -> None:
        ins = [op.Inputs(k) for k in range(op.InputsLength())]
        out = op.Outputs(0)
        opts = self._options(op, tflite.ConcatenationOptions)
        axis = opts.Axis()
        rank = len(self.tensors[out].shape)
        axis = axis % rank
        if all(i in self.nchw for i in ins) and rank == 4:
            axis = _NHWC_TO_NCHW_AXIS[axis]
            names = [self._value(i) for i in ins]
            self.nchw.add(out)
        else:
            names = [self._nhwc(i) for i in ins]
        raw = self._fresh("concat")
        self.nodes.append(helper.make_node("Concat", names, [raw], axis=axis))
        self._activation(opts.FusedActivationFunction(), raw, self.tensors[out].name)

    def _mean(self, op) -> None:
        x, a = op.Inputs(0), op.Inputs(1)
        out = op.Outputs(0)
        keep = bool(self._options(op, tflite.ReducerOptions).KeepDims())
        axes = [int(v) % len(self.tensors[x].shape) for v in np.atleast_1d(self.tensors[a].const)]
        if x in self.nchw:
            axes = [_NHWC_TO_NCHW_AXIS[v] for v in axes]
            if not keep and sorted(axes) != [2, 3]:
                raise UnsupportedTfliteError("MEAN over these axes without keep_dims changes the layout")
        self.nodes.append(
            helper.make_node("ReduceMean", [self._value(x)], [self.tensors[out].name], axes=axes, keepdims=int(keep))
        )
        if x in self.nchw and keep:
            self.nchw.add(out)

    def _fully_connected(self, op) -> None:
        x, w, b = (op.Inputs(k) for k in range(3))
        out = op.Outputs(0)
        opts = self._options(op, tflite.FullyConnectedOptions)
        weight = self.tensors[w].const
        if weight is None:
            raise UnsupportedTfliteError("FULLY_CONNECTED needs constant weights")
        flat = self._fresh("flat")
        self.nodes.append(
            helper.make_node("Reshape", [self._nhwc(x), self._init(np.array([0, -1], np.int64), "shape")], [flat])
        )
        inputs = [flat, self._init(weight.astype(np.float32), "fc_w")]
        if b >= 0:
            inputs.append(self._init(self.tensors[b].const.astype(np.float32), "fc_b"))
        raw = self._fresh("fc")
        self.nodes.append(helper.make_node("Gemm", inputs, [raw], transB=1))
        if len(self.tensors[out].shape) != 2:
            raise UnsupportedTfliteError("FULLY_CONNECTED with keep_num_dims is not supported")
        self._activation(opts.FusedActivationFunction(), raw, self.tensors[out].name)

    def _dequantize(self, op) -> None:
        x, out = op.Inputs(0), op.Outputs(0)
        if self.tensors[x].const is None or self.tensors[x].dtype != np.float16:
            raise UnsupportedTfliteError("only DEQUANTIZE of constant float16 weights is supported")
        self.tensors[out].const = self.tensors[x].const.astype(np.float32)

    def _live(self, outputs: list[str]) -> tuple[list[onnx.NodeProto], list[onnx.TensorProto]]:
        """The nodes and initialisers the named outputs depend on, in order (outputs left out of the
        conversion take the branches only they need with them)."""
        needed = set(outputs)
        live = []
        for node in reversed(self.nodes):
            if any(o in needed for o in node.output):
                live.append(node)
                needed.update(i for i in node.input if i)
        return live[::-1], [t for t in self.initializers if t.name in needed]

    def _densify_op(self, op) -> None:
        # the sparse constant was expanded when it was read (_densify): DENSIFY only passes it on
        x, out = op.Inputs(0), op.Outputs(0)
        if self.tensors[x].const is None:
            raise UnsupportedTfliteError("only DENSIFY of constant weights is supported")
        self.tensors[out].const = self.tensors[x].const

    def _strided_slice(self, op) -> None:
        x, b, e, st = (op.Inputs(k) for k in range(4))
        out = op.Outputs(0)
        opts = self._options(op, tflite.StridedSliceOptions)
        if opts.EllipsisMask() or opts.NewAxisMask() or opts.ShrinkAxisMask():
            raise UnsupportedTfliteError("STRIDED_SLICE with ellipsis, new-axis or shrink masks is not supported")
        consts = [self.tensors[k].const for k in (b, e, st)]
        if any(c is None for c in consts):
            raise UnsupportedTfliteError("STRIDED_SLICE needs constant begin, end and strides")
        shape = self.tensors[x].shape
        begin, end, strides = (np.asarray(c, dtype=np.int64).copy() for c in consts)
        big = np.iinfo(np.int64).max
        for axis in range(len(shape)):
            if opts.BeginMask() >> axis & 1:
                begin[axis] = 0 if strides[axis] > 0 else big
            if opts.EndMask() >> axis & 1:
                end[axis] = big if strides[axis] > 0 else -big
        whole = [begin[a] == 0 and end[a] >= shape[a] and strides[a] == 1 for a in range(len(shape))]
        if not whole[0]:
            raise UnsupportedTfliteError("STRIDED_SLICE across the batch axis is not supported")
        axes = [a for a in range(1, len(shape)) if not whole[a]]
        nchw = x in self.nchw
        onnx_axes = [_NHWC_TO_NCHW_AXIS[a] if nchw else a for a in axes]
        src = self._value(x) if nchw else self._nhwc(x)
        if not axes:
            self.nodes.append(helper.make_node("Identity", [src], [self.tensors[out].name]))
        else:
            inputs = [src] + [self._init(v[axes], stem) for v, stem in ((begin, "starts"), (end, "ends"))]
            inputs += [self._init(np.array(onnx_axes, np.int64), "axes"), self._init(strides[axes], "steps")]
            self.nodes.append(helper.make_node("Slice", inputs, [self.tensors[out].name]))
        if nchw:
            self.nchw.add(out)

    def _depth_to_space(self, op) -> None:
        # TensorFlow's depth_to_space on NHWC is ONNX's DepthToSpace in DCR order on NCHW
        x, out = op.Inputs(0), op.Outputs(0)
        if x not in self.nchw:
            raise UnsupportedTfliteError("DEPTH_TO_SPACE of a tensor outside the 4-D image layout")
        block = self._options(op, tflite.DepthToSpaceOptions).BlockSize()
        self.nodes.append(
            helper.make_node("DepthToSpace", [self._value(x)], [self.tensors[out].name], blocksize=block, mode="DCR")
        )
        self.nchw.add(out)

    def convert(self, graph_name: str, keep_outputs: tuple[str, ...] | None = None) -> onnx.ModelProto:
        g = self.graph
        (input_index,) = [g.Inputs(k) for k in range(g.InputsLength())]
        t_in = self.tensors[input_index]
        in_name = g.Tensors(input_index).Name().decode()
        if len(t_in.shape) != 4 or t_in.dtype != np.float32:
            raise UnsupportedTfliteError(f"expected one float NHWC image input, got {t_in.shape} {t_in.dtype}")
        self.nodes.append(helper.make_node("Transpose", [in_name], [t_in.name], perm=[0, 3, 1, 2]))
        self.nchw.add(input_index)

        handlers = {
            "CONV_2D": lambda op: self._conv(op, depthwise=False),
            "DEPTHWISE_CONV_2D": lambda op: self._conv(op, depthwise=True),
            "ADD": lambda op: self._elementwise(op, "Add", tflite.AddOptions),
            "PRELU": self._prelu,
            "MAX_POOL_2D": self._max_pool,
            "PAD": self._pad,
            "RESIZE_BILINEAR": self._resize_bilinear,
            "RESHAPE": self._reshape,
            "CONCATENATION": self._concat,
            "MEAN": self._mean,
            "FULLY_CONNECTED": self._fully_connected,
            "LOGISTIC": lambda op: self.nodes.append(
                helper.make_node("Sigmoid", [self._value(op.Inputs(0))], [self.tensors[op.Outputs(0)].name])
            ),
            "DEQUANTIZE": self._dequantize,
            "DENSIFY": self._densify_op,
            "STRIDED_SLICE": self._strided_slice,
            "DEPTH_TO_SPACE": self._depth_to_space,
        }
        for k in range(g.OperatorsLength()):
            op = g.Operators(k)
            name = self.opcodes[op.OpcodeIndex()]
            if name not in handlers:
                raise UnsupportedTfliteError(f"TFLite op {name} (operator {k}) is not supported by this converter")
            handlers[name](op)
            if name == "LOGISTIC" and op.Inputs(0) in self.nchw:
                self.nchw.add(op.Outputs(0))

        outputs = []
        for k in range(g.OutputsLength()):
            i = g.Outputs(k)
            out_name = g.Tensors(i).Name().decode()
            if keep_outputs is not None and out_name not in keep_outputs:
                continue
            self.nodes.append(helper.make_node("Identity", [self._nhwc(i)], [out_name]))
            shape = ["N", *self.tensors[i].shape[1:]]
            outputs.append(helper.make_tensor_value_info(out_name, TensorProto.FLOAT, shape))
        if keep_outputs is not None and len(outputs) != len(keep_outputs):
            raise UnsupportedTfliteError(
                f"the model has no output(s) {sorted(set(keep_outputs) - {o.name for o in outputs})}"
            )
        nodes, initializers = self._live([o.name for o in outputs])
        inputs = [helper.make_tensor_value_info(in_name, TensorProto.FLOAT, ["N", *t_in.shape[1:]])]
        graph = helper.make_graph(nodes, graph_name, inputs, outputs, initializers)
        model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="piano-serve")
        model.ir_version = 8
        onnx.checker.check_model(model)
        return model


def _index_vector(table, kind: int) -> np.ndarray:
    """A sparse dimension's segments or indices (a union of int32, uint16 and uint8 vectors)."""
    cls = {1: tflite.Int32Vector, 2: tflite.Uint16Vector, 3: tflite.Uint8Vector}.get(kind)
    if cls is None or table is None:
        raise UnsupportedTfliteError(f"sparse index vector of type {kind} is not supported")
    vec = cls()
    vec.Init(table.Bytes, table.Pos)
    return np.asarray(vec.ValuesAsNumpy(), dtype=np.int64)


def _densify(values: np.ndarray, sparsity, shape: tuple[int, ...]) -> np.ndarray:
    """The dense array of a TFLite sparse constant (TACO-style: a traversal order over the dimensions and
    their blocks, each traversed dimension dense or compressed (CSR segments and indices)), as TFLite's own
    ``FormatConverter`` expands it for the DENSIFY op."""
    order = [int(v) for v in sparsity.TraversalOrderAsNumpy()]
    block_map = [int(v) for v in sparsity.BlockMapAsNumpy()] if sparsity.BlockMapLength() else []
    rank = len(shape)
    levels = []
    for k in range(sparsity.DimMetadataLength()):
        dm = sparsity.DimMetadata(k)
        if dm.Format() == 0:  # DENSE
            levels.append((int(dm.DenseSize()), None, None))
        else:  # SPARSE_CSR
            levels.append((0, _index_vector(dm.ArraySegments(), dm.ArraySegmentsType()),
                           _index_vector(dm.ArrayIndices(), dm.ArrayIndicesType())))  # fmt: skip
    block_size = {block_map[j]: levels[order.index(rank + j)][0] for j in range(len(block_map))}
    dense = np.zeros(shape, dtype=values.dtype)

    def walk(level: int, position: int, coords: dict[int, int]) -> None:
        if level == len(order):
            index = tuple(coords[d] * block_size.get(d, 1) + coords.get(rank + block_map.index(d), 0)
                          if d in block_size else coords[d] for d in range(rank))  # fmt: skip
            dense[index] = values[position]
            return
        size, segments, indices = levels[level]
        dim = order[level]
        if segments is None:
            for i in range(size):
                walk(level + 1, position * size + i, {**coords, dim: i})
        else:
            for k in range(int(segments[position]), int(segments[position + 1])):
                walk(level + 1, k, {**coords, dim: int(indices[k])})

    walk(0, 0, {})
    return dense


def tflite_to_onnx(data: bytes, graph_name: str = "tflite", outputs: tuple[str, ...] | None = None) -> onnx.ModelProto:
    """Translate a float TFLite model (bytes of the ``.tflite`` file) to an ONNX model with a dynamic batch axis;
    ``outputs``: only these of the model's outputs (by TFLite name), and only what they need (default: all).

    Raises:
        UnsupportedTfliteError: the model uses an op, option or data type outside the translated set.
    """
    return _Converter(data).convert(graph_name, outputs)


def input_output_names(data: bytes) -> tuple[list[str], list[str]]:
    """Names of the TFLite model's input and output tensors (kept by the ONNX model)."""
    g = tflite.Model.GetRootAsModel(data, 0).Subgraphs(0)
    ins = [g.Tensors(g.Inputs(k)).Name().decode() for k in range(g.InputsLength())]
    outs = [g.Tensors(g.Outputs(k)).Name().decode() for k in range(g.OutputsLength())]
    return ins, outs
