"""FRED's box-only sequence rows (``lstm``, ``transformer``) with their scale head and calibration as
numba kernels, for the online forecaster's few tracks at a time.

Through PyTorch a one-track step of these rows took 1.46 (lstm) and 1.75 ms (transformer) p50
(docs/online.md, the table before this module); here the forward pass of
:class:`~dronecast.residual.sequence.SequenceForecaster` runs as loops over each window in float32 from
the row's own weights, as PyTorch runs it (float32 products and sums; a layer norm's variance and scaling,
the softmax's exponentials and the LSTM's gates' exponentials in float64), then the spread of
:class:`~dronecast.residual.fused.FusedSpread` in float64. The LSTM's input layer is folded into its first
layer's input weights (two affine maps are one).
tests/test_fused_sequence.py compares the boxes and spreads with the PyTorch row's. ``cnn-transformer``
keeps the PyTorch path (its ResNet dominates).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
import torch

from dronecast.errors import DronecastError
from dronecast.residual.fused import FusedSpread
from dronecast.residual.run import TrainedRow
from dronecast.residual.sequence import SequenceForecaster


def _f32(t: torch.Tensor) -> np.ndarray:
    return np.ascontiguousarray(t.detach().cpu().to(torch.float64).numpy(), dtype=np.float32)


def _stacked(layers, name: str, transpose: bool = False) -> np.ndarray:
    """[L, ...] float32: each encoder layer's parameter ``name`` (a dotted path), transposed when asked."""
    out = []
    for layer in layers:
        value = layer
        for part in name.split("."):
            value = getattr(value, part)
        out.append(value.detach().t() if transpose else value.detach())
    return _f32(torch.stack(out))


# The most windows at once for which these kernels beat PyTorch's batched forward (one CPU thread, ms per
# track, kernels against PyTorch, 2026-12-17 on a shared 2-core machine: lstm 0.30 / 0.33 at 4 windows,
# 0.29 / 0.22 at 10; transformer 0.20 / 0.20 at 10, 0.19 / 0.12 at 30); beyond, PyTorch's batched
# matrix products win and the forecaster uses them.
MAX_BATCH = {"lstm": 4, "transformer": 10}


@dataclass(frozen=True)
class FusedSequenceRow:
    """A :class:`TrainedRow` of FRED's ``lstm`` or ``transformer`` as float32 arrays for its kernel
    (build it with :meth:`from_row`; None there for other rows)."""

    variant: str
    history_len: int  # the boxes a window's history has (the future head reads every token)
    token_shift: np.ndarray  # [5]
    token_scale: np.ndarray
    weights: tuple  # the encoder's arrays, in its kernel's argument order
    future_head: np.ndarray  # [width + 5·S, 4·T] transposed
    future_bias: np.ndarray  # [4·T]
    future_scale: np.ndarray  # [T, 4]
    spread: FusedSpread

    @property
    def max_batch(self) -> int:
        """The most windows per call worth giving these kernels (more: the PyTorch row is faster)."""
        return MAX_BATCH[self.variant]

    @classmethod
    def from_row(cls, row: TrainedRow) -> FusedSequenceRow | None:
        """The fused form of ``row``, or None where it has none (residual rows, cnn-transformer, and a
        sequence model built otherwise than :class:`SequenceForecaster` builds it: PyTorch runs those)."""
        model = row.model
        if not isinstance(model, SequenceForecaster) or model.config.variant not in ("lstm", "transformer"):
            return None
        if not _as_built(model):
            return None
        embed_w, embed_b = model.embed.weight.detach().double(), model.embed.bias.detach().double()
        if model.config.variant == "lstm":
            lstm = model.encoder
            w_ih0 = lstm.weight_ih_l0.detach().double()
            bias = [(getattr(lstm, f"bias_ih_l{k}") + getattr(lstm, f"bias_hh_l{k}")).detach().double() for k in (0, 1)]
            weights = (_f32((w_ih0 @ embed_w).t()), _f32(w_ih0 @ embed_b + bias[0]),  # the input layer folded in
                       _f32(lstm.weight_hh_l0.t()), _f32(lstm.weight_ih_l1.t()), _f32(lstm.weight_hh_l1.t()),
                       _f32(bias[1]))
        else:
            layers = list(model.encoder.layers)
            first = layers[0]
            weights = (_f32(embed_w.t()), _f32(embed_b), _f32(model.position[1:]),
                       _stacked(layers, "self_attn.in_proj_weight", True), _stacked(layers, "self_attn.in_proj_bias"),
                       _stacked(layers, "self_attn.out_proj.weight", True), _stacked(layers, "self_attn.out_proj.bias"),
                       _stacked(layers, "norm1.weight"), _stacked(layers, "norm1.bias"),
                       _stacked(layers, "linear1.weight", True), _stacked(layers, "linear1.bias"),
                       _stacked(layers, "linear2.weight", True), _stacked(layers, "linear2.bias"),
                       _stacked(layers, "norm2.weight"), _stacked(layers, "norm2.bias"),
                       np.float32(first.norm1.eps), first.self_attn.num_heads)
        return cls(model.config.variant, model.history_len, _f32(model.token_shift), _f32(model.token_scale), weights,
                   _f32(model.future_head.weight.t()), _f32(model.future_head.bias), _f32(model.future_scale),
                   FusedSpread.from_row(row))

    def forecast(self, history_boxes: np.ndarray, history_t_s: np.ndarray, future_t_s: np.ndarray,
                 state: np.ndarray | None, cv_std: np.ndarray, image: np.ndarray | None = None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(boxes, calibrated std) [B,T,4] float64 and [B] False (these rows have no range guard), for
        history [B,S,4], [B,S] (normalized; s), future times [T] (s after the last box: the row's whole
        label grid) and the CV filter's std [B,T,4] there, as :meth:`FusedRow.forecast
        <dronecast.residual.fused.FusedRow.forecast>` (``state`` and ``image`` are not read)."""
        self.spread.check(history_boxes, future_t_s, cv_std, self.history_len)
        if history_boxes.shape[1] != self.history_len:
            raise DronecastError(f"the fused {self.variant} row reads {self.history_len} history boxes, got "
                                 f"{history_boxes.shape[1]}")
        boxes = np.ascontiguousarray(history_boxes, dtype=np.float64)
        t_s = np.ascontiguousarray(history_t_s, dtype=np.float64)
        tokens = tokens_kernel(boxes, t_s, self.token_shift, self.token_scale)
        summary = (lstm_kernel if self.variant == "lstm" else transformer_kernel)(tokens, *self.weights)
        mean = boxes_kernel(summary, tokens, boxes, self.future_head, self.future_bias, self.future_scale,
                            len(future_t_s))
        std = self.spread.apply(boxes, t_s, mean, cv_std)
        return mean, std, np.zeros(len(boxes), np.bool_)


def _as_built(model: SequenceForecaster) -> bool:
    """Whether the encoder is the one the kernels compute: a 2-layer unidirectional LSTM with biases, batch
    first; or post-norm Transformer layers with ReLU, biases, one LayerNorm eps, batch first, no final norm."""
    encoder = model.encoder
    if model.config.variant == "lstm":
        return (encoder.num_layers == 2 and not encoder.bidirectional and not encoder.proj_size and encoder.bias
                and encoder.batch_first)
    layers = list(encoder.layers)
    eps = layers[0].norm1.eps
    return encoder.norm is None and all(
        not layer.norm_first and layer.activation_relu_or_gelu == 1 and layer.self_attn.batch_first
        and layer.norm1.eps == layer.norm2.eps == eps
        and all(part is not None for part in (layer.self_attn.in_proj_bias, layer.self_attn.out_proj.bias,
                                              layer.linear1.bias, layer.linear2.bias, layer.norm1.weight,
                                              layer.norm1.bias, layer.norm2.weight, layer.norm2.bias))
        for layer in layers)


@numba.njit(cache=True)
def tokens_kernel(boxes, t, shift, scale):
    """[B,S,5] float32 standardized tokens: each box (as float32) relative to the final one, and its
    time relative to the final one, as ``SequenceForecaster._tokens``."""
    n, steps = boxes.shape[0], boxes.shape[1]
    tokens = np.empty((n, steps, 5), np.float32)
    for i in range(n):
        for s in range(steps):
            for c in range(4):
                offset = np.float32(boxes[i, s, c]) - np.float32(boxes[i, steps - 1, c])
                tokens[i, s, c] = (offset - shift[c]) / scale[c]
            offset = np.float32(t[i, s]) - np.float32(t[i, steps - 1])
            tokens[i, s, 4] = (offset - shift[4]) / scale[4]
    return tokens


@numba.njit(cache=True, inline="always")
def _add_rows(x, k, w_t, out):
    """out [m] += x[k:k+8] @ w_t[k:k+8] (fewer where n ends first): eight rows of w_t per pass over out, so
    a pass loads and stores out once for eight multiply-adds, where one row a pass is bound by those loads
    and stores (the LSTM's recurrence, 128 × 512, took 8.4 against 4.6 µs a step; an ad hoc script,
    2026-12-21). Float32 sums in another order than one row at a time: rounding, far below 0.01 px."""
    if k + 8 <= w_t.shape[0]:
        x0, x1, x2, x3, x4, x5, x6, x7 = x[k], x[k + 1], x[k + 2], x[k + 3], x[k + 4], x[k + 5], x[k + 6], x[k + 7]
        for j in range(w_t.shape[1]):
            out[j] += (x0 * w_t[k, j] + x1 * w_t[k + 1, j] + x2 * w_t[k + 2, j] + x3 * w_t[k + 3, j]
                       + x4 * w_t[k + 4, j] + x5 * w_t[k + 5, j] + x6 * w_t[k + 6, j] + x7 * w_t[k + 7, j])
    else:
        for r in range(k, w_t.shape[0]):
            xr = x[r]
            for j in range(w_t.shape[1]):
                out[j] += xr * w_t[r, j]


@numba.njit(cache=True, inline="always")
def _dense(x, w_t, bias, out):
    """out = bias + x @ w_t; x [n], w_t [n, m] → out [m]. fused.py's ``_dense_layer`` without its ReLU,
    written here again because numba's cache of these kernels would not see a change to fused.py."""
    out[:] = bias
    for k in range(0, w_t.shape[0], 8):
        _add_rows(x, k, w_t, out)


@numba.njit(cache=True)
def boxes_kernel(summary, tokens, boxes, head_t, bias, future_scale, steps):
    """[B,T,4] float64 boxes: the final box (float32) plus the future head on [summary, tokens] scaled,
    clamped to [0, 1], for the first ``steps`` of its steps."""
    n, width = summary.shape[0], summary.shape[1]
    flat = tokens.shape[1] * tokens.shape[2]
    features = np.empty(width + flat, np.float32)
    offsets = np.empty(head_t.shape[1], np.float32)
    mean = np.empty((n, steps, 4))
    for i in range(n):
        features[:width] = summary[i]
        features[width:] = tokens[i].reshape(flat)
        _dense(features, head_t, bias, offsets)
        for k in range(steps):
            for c in range(4):
                box = np.float32(boxes[i, boxes.shape[1] - 1, c]) + offsets[4 * k + c] * future_scale[k, c]
                mean[i, k, c] = min(max(box, np.float32(0)), np.float32(1))
    return mean


@numba.njit(cache=True)
def lstm_kernel(tokens, w_in0, b0, w_hh0, w_in1, w_hh1, b1):
    """The last output [B,H] of a 2-layer LSTM over ``tokens`` [B,S,5] (PyTorch's gate order i, f, g, o);
    layer 0's input weights ``w_in0`` [5, 4H] already include the embedding. Layer by layer: the input
    part of a layer's gates for every step first (its weights read once), then the recurrence."""
    n, steps = tokens.shape[0], tokens.shape[1]
    hidden = w_hh0.shape[0]
    out = np.empty((n, hidden), np.float32)
    pre = np.empty((steps, 4 * hidden), np.float32)
    seq = np.empty((steps, hidden), np.float32)
    h, c = np.empty(hidden, np.float32), np.empty(hidden, np.float32)
    gates = np.empty(4 * hidden, np.float32)
    e, tanh_c = np.empty(4 * hidden), np.empty(hidden)  # the cell's scratch
    for i in range(n):
        _rows_times(tokens[i], w_in0, b0, pre)
        for layer in range(2):
            w_hh = w_hh0 if layer == 0 else w_hh1
            h[:] = 0
            c[:] = 0
            for s in range(steps):
                _dense(h, w_hh, pre[s], gates)
                _cell(gates, h, c, e, tanh_c)
                seq[s] = h
            if layer == 0:
                _rows_times(seq, w_in1, b1, pre)
        out[i] = h
    return out


FAST = {"contract", "reassoc", "afn", "arcp"}  # fastmath without its no-NaN / no-inf promises: NaN stays NaN


@numba.njit(cache=True, fastmath=FAST, inline="always")
def _exp(x):
    """exp(x) for |x| ≤ 40 (clamped beyond: the gates saturate long before) to 3e-7 relative, in float64
    arithmetic a loop can vectorize (numba's exp cannot): exp(x/64) by its Taylor series to degree 9,
    squared 6 times. The LSTM's gates take 5 exponentials per unit and step: with numba's, half its time."""
    y = min(max(x, -40.0), 40.0) * (1.0 / 64)
    p = 1.0 + y * (1.0 + y * (1 / 2 + y * (1 / 6 + y * (1 / 24 + y * (1 / 120 + y * (1 / 720 + y * (
        1 / 5040 + y * (1 / 40320 + y / 362880))))))))
    for _ in range(6):
        p = p * p
    return p


@numba.njit(cache=True, fastmath=FAST)  # not inlined: its caller's flags would apply, and it would not vectorize
def _cell(gates, h, c, e, tanh_c):
    """One LSTM cell step in place: gates [4H] (i, f, g, o) → c = f·c + i·g, h = o·tanh(c); ``e`` [4H] and
    ``tanh_c`` [H] float64 scratch. Each exponential in a loop of its own (σ(x) = 1 / (1 + e^−x), tanh(x)
    = 2σ(2x) − 1): a loop that also combines the gates did not vectorize, and the cell took 6.3 against
    1.9 µs (H = 128; an ad hoc script, 2026-12-21; the same numbers)."""
    hidden = h.shape[0]
    for j in range(4 * hidden):  # e^−x for the sigmoids, e^−2x for g's tanh
        e[j] = _exp((-2.0 if 2 * hidden <= j < 3 * hidden else -1.0) * np.float64(gates[j]))
    for j in range(hidden):
        c_j = c[j] / (1.0 + e[hidden + j]) + (2.0 / (1.0 + e[2 * hidden + j]) - 1.0) / (1.0 + e[j])
        c[j] = c_j
        tanh_c[j] = -2.0 * c_j
    for j in range(hidden):
        tanh_c[j] = _exp(tanh_c[j])
    for j in range(hidden):
        h[j] = (2.0 / (1.0 + tanh_c[j]) - 1.0) / (1.0 + e[3 * hidden + j])


@numba.njit(cache=True)
def _rows_times(x, w_t, bias, out):
    """out [S, M] = x [S, N] @ w_t [N, M] + bias [M] (each eight rows of w_t read once, for every s)."""
    for s in range(x.shape[0]):
        out[s] = bias
    for k in range(0, w_t.shape[0], 8):
        for s in range(x.shape[0]):
            _add_rows(x[s], k, w_t, out[s])


@numba.njit(cache=True)
def _layer_norm(x, weight, bias, eps):
    """Each row of x [S, W] normalized in place (biased variance, as PyTorch's LayerNorm)."""
    width = x.shape[1]
    for s in range(x.shape[0]):
        mean = np.float32(0)
        for j in range(width):
            mean += x[s, j]
        mean /= width
        var = np.float32(0)
        for j in range(width):
            var += (x[s, j] - mean) ** 2
        inv = np.float32(1) / np.sqrt(var / width + eps)
        for j in range(width):
            x[s, j] = (x[s, j] - mean) * inv * weight[j] + bias[j]


@numba.njit(cache=True)
def transformer_kernel(tokens, embed_w, embed_b, position, in_w, in_b, out_w, out_b, norm1_w, norm1_b,
                       ff1_w, ff1_b, ff2_w, ff2_b, norm2_w, norm2_b, eps, heads):
    """The mean over tokens [B,W] of a post-norm Transformer encoder (ReLU feed-forward, no dropout) over
    the embedded ``tokens`` [B,S,5] plus their position embeddings; every layer's weights stacked [L,...]."""
    n, steps = tokens.shape[0], tokens.shape[1]
    width, layers = embed_w.shape[1], in_w.shape[0]
    head_width = width // heads
    scale = np.float32(1 / np.sqrt(head_width))
    out = np.empty((n, width), np.float32)
    x = np.empty((steps, width), np.float32)
    qkv = np.empty((steps, 3 * width), np.float32)
    attended, projected = np.empty((steps, width), np.float32), np.empty((steps, width), np.float32)
    ff = np.empty((steps, ff1_w.shape[2]), np.float32)
    weights = np.empty(steps, np.float32)
    for i in range(n):
        _rows_times(tokens[i], embed_w, embed_b, x)
        x += position[:steps]
        for layer in range(layers):
            _rows_times(x, in_w[layer], in_b[layer], qkv)
            for h in range(heads):
                q0, k0, v0 = h * head_width, width + h * head_width, 2 * width + h * head_width
                for s in range(steps):
                    top = -np.inf
                    for r in range(steps):
                        dot = np.float32(0)
                        for d in range(head_width):
                            dot += qkv[s, q0 + d] * qkv[r, k0 + d]
                        weights[r] = dot * scale
                        top = max(top, weights[r])
                    total = np.float32(0)
                    for r in range(steps):
                        weights[r] = np.exp(weights[r] - top)
                        total += weights[r]
                    for d in range(head_width):
                        attended[s, q0 + d] = 0
                    for r in range(steps):
                        w = weights[r] / total
                        for d in range(head_width):
                            attended[s, q0 + d] += w * qkv[r, v0 + d]
            _rows_times(attended, out_w[layer], out_b[layer], projected)
            x += projected
            _layer_norm(x, norm1_w[layer], norm1_b[layer], eps)
            _rows_times(x, ff1_w[layer], ff1_b[layer], ff)
            for s in range(steps):
                for j in range(ff.shape[1]):
                    ff[s, j] = max(ff[s, j], np.float32(0))
            _rows_times(ff, ff2_w[layer], ff2_b[layer], projected)
            x += projected
            _layer_norm(x, norm2_w[layer], norm2_b[layer], eps)
        for j in range(width):
            total = np.float32(0)
            for s in range(steps):
                total += x[s, j]
            out[i, j] = total / steps
    return out
