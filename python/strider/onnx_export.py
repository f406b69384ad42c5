"""A policy blob as a standard ONNX model: the deployable policy — observation normaliser,
GNN rounds (or MLP), per-joint head, embedding tables as initialisers, action limits — with
the task as an input, for onnxruntime and any other ONNX consumer.

The graph computes what strider's runtime computes, in float32: the normaliser with the
blob's `sqrt(var + eps)`, the runtime's rational tanh (the same coefficients and clamp, so
not ONNX's own `Tanh`), each node's neighbour mean, the L2 normalisation with its 1e-12
floor, and the clamp to the action limits. Only the summation order of the products may
differ from the runtime's.

Inputs: ``obs`` float32 ``[N, obs_dim]`` (raw observations), ``robot`` and ``ground`` int64
``[N]`` (embedding rows; see ``Policy.manifest``'s ``robots`` and ``grounds``). Output:
``action`` float32 ``[N, action_dim]``.
"""

from __future__ import annotations

import numpy as np

# The runtime's tanh (`runtime/src/math.rs`): x·P(x²)/Q(x²) on x clamped to ±TANH_CLAMP.
TANH_CLAMP = np.float32(7.9988117)
TANH_P = np.array(
    [-2.7607685e-16, 2.0001879e-13, -8.6046715e-11, 5.122297e-8, 1.4857224e-5, 6.3726193e-4, 4.8935246e-3],
    dtype=np.float32,
)
TANH_Q = np.array([1.1982584e-6, 1.1853471e-4, 2.2684346e-3, 4.8935252e-3], dtype=np.float32)


class _Graph:
    """Collects nodes and initialisers with unique names."""

    def __init__(self, onnx):
        self.onnx = onnx
        self.nodes = []
        self.inits = []
        self.count = 0

    def name(self, base: str) -> str:
        self.count += 1
        return f"{base}_{self.count}"

    def const(self, base: str, value) -> str:
        n = self.name(base)
        self.inits.append(self.onnx.numpy_helper.from_array(np.asarray(value), n))
        return n

    def op(self, op: str, inputs, base: str = "t", **attrs) -> str:
        out = self.name(base)
        self.nodes.append(self.onnx.helper.make_node(op, list(inputs), [out], **attrs))
        return out

    def tanh(self, x: str) -> str:
        lo, hi = self.const("tanh_lo", -TANH_CLAMP), self.const("tanh_hi", TANH_CLAMP)
        x = self.op("Clip", [x, lo, hi])
        x2 = self.op("Mul", [x, x])
        p = self.const("tanh_p", TANH_P[0])
        for c in TANH_P[1:]:
            p = self.op("Add", [self.op("Mul", [p, x2]), self.const("tanh_p", c)])
        q = self.const("tanh_q", TANH_Q[0])
        for c in TANH_Q[1:]:
            q = self.op("Add", [self.op("Mul", [q, x2]), self.const("tanh_q", c)])
        return self.op("Div", [self.op("Mul", [x, p]), q])

    def dense(self, x: str, w: np.ndarray, b: np.ndarray, tanh: bool) -> str:
        """`x @ Wᵀ + b` on the last axis, then the runtime's tanh if asked."""
        y = self.op("Add", [self.op("MatMul", [x, self.const("w", w.T.copy())]), self.const("b", b.reshape(-1))])
        return self.tanh(y) if tanh else y


def export_onnx(policy, path: str, opset: int = 17) -> None:
    """Writes ``policy`` (a ``strider.Policy``) as an ONNX model to ``path``."""
    import onnx

    m, t = policy.manifest, policy.tensors
    g = _Graph(onnx)
    obs_dim, joints = m["obs_dim"], m["action_dim"]
    sd = np.sqrt(t["ObsVar"].reshape(-1) + np.float32(m["obs_eps"])).astype(np.float32)
    z = g.op("Div", [g.op("Sub", ["obs", g.const("obs_mean", t["ObsMean"].reshape(-1))]), g.const("obs_sd", sd)])
    clip = np.float32(m["obs_clip"])
    z = g.op("Clip", [z, g.const("clip_lo", -clip), g.const("clip_hi", clip)])
    emb = []
    if "RobotEmbedding" in t:
        emb.append(g.op("Gather", [g.const("robot_table", t["RobotEmbedding"]), "robot"], axis=0))
    if "EnvEmbedding" in t:
        emb.append(g.op("Gather", [g.const("ground_table", t["EnvEmbedding"]), "ground"], axis=0))
    layers = len(m["layers"])

    def head(x: str) -> str:
        for k in range(layers + 1):
            x = g.dense(x, t[f"LayerWeight({k})"], t[f"LayerBias({k})"], tanh=k < layers)
        return x

    if m["method"] != "gnn-embedding":
        action = head(g.op("Concat", [z] + emb, axis=1) if emb else z)
    else:
        action = _gnn(g, m, t, z, emb, head)
    low, high = t["ActionLow"].reshape(-1), t["ActionHigh"].reshape(-1)
    action = g.op("Max", [g.op("Min", [action, g.const("high", high)]), g.const("low", low)])
    g.nodes.append(onnx.helper.make_node("Identity", [action], ["action"]))
    graph = onnx.helper.make_graph(
        g.nodes,
        "strider_policy",
        [
            onnx.helper.make_tensor_value_info("obs", onnx.TensorProto.FLOAT, ["N", obs_dim]),
            onnx.helper.make_tensor_value_info("robot", onnx.TensorProto.INT64, ["N"]),
            onnx.helper.make_tensor_value_info("ground", onnx.TensorProto.INT64, ["N"]),
        ],
        [onnx.helper.make_tensor_value_info("action", onnx.TensorProto.FLOAT, ["N", joints])],
        initializer=g.inits,
    )
    model = onnx.helper.make_model(
        graph,
        opset_imports=[onnx.helper.make_opsetid("", opset)],
        producer_name="strider",
        doc_string=f"strider {m['method']} policy: {m['note']} (blob CRC-32 {m['crc32']:#010x})",
    )
    onnx.checker.check_model(model)
    onnx.save(model, path)


def _gnn(g: _Graph, m: dict, t: dict, z: str, emb: list, head) -> str:
    """The GNN rounds and the per-joint head; returns ``[N, joints]``."""
    nodes, joints, hidden = m["action_dim"] + 1, m["action_dim"], m["hidden"]
    slots = np.asarray(m["slots"], dtype=np.int64).reshape(nodes, 5)
    # Slot 255 reads an appended zero column.
    idx = np.where(slots == 255, m["obs_dim"], slots).reshape(-1)
    zeros = g.op("Mul", [g.op("Slice", [z, g.const("s0", np.array([0])), g.const("s1", np.array([1])), g.const("ax", np.array([1]))]), g.const("zero", np.float32(0))])
    padded = g.op("Concat", [z, zeros], axis=1)
    h = g.op("Reshape", [g.op("Gather", [padded, g.const("slots", idx)], axis=1), g.const("shape", np.array([0, nodes, 5]))])
    edges = np.asarray(m["edges"], dtype=np.int64).reshape(-1, 2)
    mean = np.zeros((nodes, nodes), dtype=np.float32)
    for i in range(nodes):
        nb = [b if a == i else a for a, b in edges if i in (a, b)]
        for j in nb:
            mean[i, j] += np.float32(1.0) / np.float32(len(nb))
    a_mean = g.const("neighbour_mean", mean)
    for r in range(m["rounds"]):
        agg = g.op("MatMul", [a_mean, h])
        x = g.op("Concat", [h, agg], axis=2)
        y = g.dense(x, t[f"RoundWeight({r})"], t[f"RoundBias({r})"], tanh=True)
        for k in range(1, m["update_layers"]):
            y = g.dense(y, t[f"RoundLayerWeight({r}, {k})"], t[f"RoundLayerBias({r}, {k})"], tanh=True)
        norm = g.op("Sqrt", [g.op("ReduceSum", [g.op("Mul", [y, y]), g.const("axis2", np.array([2]))], keepdims=1)])
        norm = g.op("Max", [norm, g.const("floor", np.float32(1e-12))])
        h = g.op("Div", [y, norm])
    per_joint = g.op("Slice", [h, g.const("j0", np.array([1])), g.const("j1", np.array([nodes])), g.const("ax1", np.array([1]))])
    shape = g.op("Shape", [per_joint])
    parts = [per_joint]
    torso = g.op("Slice", [h, g.const("t0", np.array([0])), g.const("t1", np.array([1])), g.const("ax1", np.array([1]))])
    parts.append(g.op("Expand", [torso, g.op("Concat", [g.op("Slice", [shape, g.const("a", np.array([0])), g.const("b", np.array([2]))]), g.const("h", np.array([hidden]))], axis=0)]))
    for e in emb:
        e3 = g.op("Unsqueeze", [e, g.const("ax1", np.array([1]))])
        width = g.op("Slice", [g.op("Shape", [e3]), g.const("c", np.array([2])), g.const("d", np.array([3]))])
        target = g.op("Concat", [g.op("Slice", [shape, g.const("a", np.array([0])), g.const("b", np.array([2]))]), width], axis=0)
        parts.append(g.op("Expand", [e3, target]))
    out = head(g.op("Concat", parts, axis=2))
    return g.op("Reshape", [out, g.const("shape", np.array([0, joints]))])
