"""A residual row (linear, mlp, cnn) with its scale head and calibration as one numba kernel.

The online forecaster (:mod:`dronecast.deploy.online`) asks for a few tracks at a time, often one.
Through PyTorch such a forecast is some 150 operator calls (the 24-step rollout calls the head once
per step), 4 to 9 ms for one track (measured); here the same arithmetic runs as plain loops over each window,
in float64 from the float32 weights: the boxes of :meth:`ResidualForecaster.rollout
<dronecast.residual.model.ResidualForecaster.rollout>`, the spread of :class:`~dronecast.residual.scale.ScaleHead`
and :meth:`Calibration.apply <dronecast.metrics.uncertainty.Calibration.apply>`, and the range guard's
abstentions, to float32 rounding (tests/test_fused.py compares them). Matrix-vector products are
written output-innermost over transposed weights, so that the inner loop vectorizes without
reordering any sum.

A CNN row's image encoder (a ResNet) runs in PyTorch, each batch norm folded into the convolution
before it (:func:`inference_encoder`: a third fewer operator calls), its encoding then goes into the
kernel with the rest; FRED's lstm and transformer have their own kernels (:mod:`dronecast.residual.fused_sequence`).
"""

from __future__ import annotations

import copy
import sys
from dataclasses import dataclass
from typing import ClassVar

import numba
import numpy as np
import torch
from torch.nn.utils.fusion import fuse_conv_bn_eval

from dronecast.errors import DronecastError
from dronecast.metrics.uncertainty import std_floor
from dronecast.residual.model import RANGE_FLOOR, RANGE_MARGIN, ResidualForecaster, ResNet18Encoder
from dronecast.residual.run import TrainedRow
from dronecast.residual.scale import LOG_FACTOR_BOUND


def inference_encoder(encoder: ResNet18Encoder) -> ResNet18Encoder:
    """A copy of a ResNet encoder for inference: every batch norm (its running statistics) folded into the
    convolution before it, the same function to float32 rounding with a third fewer operator calls (one
    16-channel encoding of a cutout on one CPU thread: 2.24 against 2.70 ms, p50, an idle 2-core machine;
    a batch of 100 is no faster)."""
    out = copy.deepcopy(encoder).eval()
    out.stem[0], out.stem[1] = fuse_conv_bn_eval(out.stem[0], out.stem[1]), torch.nn.Identity()
    for block in out.blocks:
        block.conv1, block.bn1 = fuse_conv_bn_eval(block.conv1, block.bn1), torch.nn.Identity()
        block.conv2, block.bn2 = fuse_conv_bn_eval(block.conv2, block.bn2), torch.nn.Identity()
        if len(block.shortcut):
            block.shortcut = torch.nn.Sequential(fuse_conv_bn_eval(block.shortcut[0], block.shortcut[1]))
    return out


def _f64(t: torch.Tensor) -> np.ndarray:
    return np.ascontiguousarray(t.detach().cpu().double().numpy())


def _transposed(layer: torch.nn.Linear) -> tuple[np.ndarray, np.ndarray]:
    """(weight [in, out], bias [out]) float64: y = b + x @ wT."""
    return _f64(layer.weight.t()), _f64(layer.bias)


@dataclass(frozen=True)
class FusedRow:
    """A :class:`TrainedRow` of the linear, mlp or cnn variant as float64 arrays for :func:`rollout_kernel`
    (build it with :meth:`from_row`; None there for other rows), and a CNN row's image encoder."""

    history_steps: int
    history_shift: np.ndarray  # [5·steps] φ_h standardization
    history_scale: np.ndarray
    state_shift: np.ndarray  # [8] FS standardization
    state_scale: np.ndarray
    range_low: np.ndarray  # [5·steps + 8] the training range of [φ_h, FS]
    range_high: np.ndarray
    history_layers: tuple  # mlp, cnn: (w1T, b1, w2T, b2) of φ_h's encoder; linear: empty arrays
    head_context: np.ndarray  # [C, H] the head's first layer on the window's context
    head_step: np.ndarray  # [9, H] and on (x_k, Δt_k)
    head_bias: np.ndarray  # [H]
    head_out: np.ndarray  # mlp, cnn: [H, 4] the second layer (after ReLU); linear: [0, 4] (none)
    head_out_bias: np.ndarray  # [4]
    spread: FusedSpread  # the scale head and calibration
    image_encoder: torch.nn.Module | None  # cnn: the ResNet of the cutout (PyTorch)
    # any batch: at 1 and at 100 tracks the kernel beats the PyTorch row (docs/online.md, Latency)
    max_batch: ClassVar[int] = sys.maxsize

    @classmethod
    def from_row(cls, row: TrainedRow) -> FusedRow | None:
        """The fused form of ``row``, or None where it has none (FRED's sequence rows)."""
        model = row.model
        if not isinstance(model, ResidualForecaster):
            return None
        steps = model.config.history_steps
        if model.config.variant != "linear":
            history = (*_transposed(model.history[0]), *_transposed(model.history[2]))
            first = model.head[0]
            out, out_bias = _transposed(model.head[2])
        else:  # one layer: the head's first is its last, and there is no φ_h encoder
            history = (np.zeros((0, 0)), np.zeros(0), np.zeros((0, 0)), np.zeros(0))
            first = model.head
            out, out_bias = np.zeros((0, 4)), np.zeros(4)
        w1, b1 = _transposed(first)
        return cls(steps, _f64(model.history_shift), _f64(model.history_scale), _f64(model.state_shift),
                   _f64(model.state_scale), _f64(model.range_low), _f64(model.range_high), history,
                   np.ascontiguousarray(w1[:-9]), np.ascontiguousarray(w1[-9:]), b1, out, out_bias,
                   FusedSpread.from_row(row),
                   None if getattr(model, "image", None) is None else inference_encoder(model.image))

    def forecast(self, history_boxes: np.ndarray, history_t_s: np.ndarray, future_t_s: np.ndarray,
                 state: np.ndarray, cv_std: np.ndarray, image: np.ndarray | None = None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(boxes, calibrated std) [B,T,4] and which windows the range guard abstained on [B] bool, for
        history [B,S,4], [B,S] (normalized; s), future times [T] (s after the last box: the row's whole
        label grid, T its horizon steps), the CV filter's final state [B,4,2] and its std [B,T,4] there,
        and for a CNN row the cutouts [B,3,64,64] in [0, 1]. (The model's ``last_abstained`` is not set.)"""
        b, t = len(history_boxes), len(future_t_s)
        if state.shape != (b, 4, 2):
            raise DronecastError(f"the fused row needs the CV filter's state [{b},4,2], got {state.shape}")
        self.spread.check(history_boxes, future_t_s, cv_std, self.history_steps)
        if self.image_encoder is None:
            image_code = np.zeros((len(history_boxes), 0))
        else:
            if image is None:
                raise DronecastError("a cnn row needs its cutouts")
            with torch.no_grad():
                image_code = self.image_encoder(torch.from_numpy(np.ascontiguousarray(image, dtype=np.float32))
                                                ).double().numpy()
        boxes = np.ascontiguousarray(history_boxes, dtype=np.float64)
        t_s = np.ascontiguousarray(history_t_s, dtype=np.float64)
        mean, abstained = np.empty((b, t, 4)), np.empty(b, np.bool_)
        rollout_kernel(boxes, t_s, np.ascontiguousarray(future_t_s, dtype=np.float64),
                       np.ascontiguousarray(state, np.float64), image_code, self.history_steps, self.history_shift,
                       self.history_scale, self.state_shift, self.state_scale, self.range_low, self.range_high,
                       *self.history_layers, self.head_context, self.head_step, self.head_bias, self.head_out,
                       self.head_out_bias, RANGE_MARGIN, RANGE_FLOOR, mean, abstained)
        return mean, self.spread.apply(boxes, t_s, mean, cv_std), abstained


@dataclass(frozen=True)
class FusedSpread:
    """A row's scale head (:class:`~dronecast.residual.scale.ScaleHead`) and calibration as float64 arrays
    for :func:`spread_kernel`: the calibrated std of any row's forecast (residual or sequence)."""

    history_steps: int  # the scale head's history steps
    shift: np.ndarray  # [W] its input standardization
    scale: np.ndarray
    layers: tuple  # (w1T, b1, w2T, b2, w3T, b3)
    temperature: np.ndarray  # [T,4] the calibration
    empirical_std: np.ndarray  # [T,4]
    floor: np.ndarray  # [4] normalized std floor

    @classmethod
    def from_row(cls, row: TrainedRow) -> FusedSpread:
        """The arrays of ``row``'s scale head and calibration, for its whole horizon."""
        net, calibration, t = row.head.net, row.calibration, row.horizon_steps
        if net[-1].out_features != 4 * t or len(calibration.temperature) < t:
            raise DronecastError(f"row {row.model.config.name}: its scale head gives {net[-1].out_features // 4} steps "
                                 f"and its calibration {len(calibration.temperature)}, for a horizon of {t} steps")
        return cls(row.head.config.history_steps, _f64(row.head.shift), _f64(row.head.scale),
                   (*_transposed(net[0]), *_transposed(net[2]), *_transposed(net[4])),
                   np.ascontiguousarray(calibration.temperature[:t], dtype=np.float64),
                   np.ascontiguousarray(calibration.empirical_std[:t], dtype=np.float64),
                   _f64(std_floor(torch.zeros(1, dtype=torch.float64), calibration.sensor_px)))

    def check(self, history_boxes: np.ndarray, future_t_s: np.ndarray, cv_std: np.ndarray, row_steps: int) -> None:
        """A DronecastError unless the kernels can read these: at least the row's and the head's history
        boxes, the head's forecast steps, the CV filter's std [B,T,4]."""
        b, t = len(history_boxes), len(future_t_s)
        if cv_std.shape != (b, t, 4):
            raise DronecastError(f"the fused row needs the CV filter's std [{b},{t},4], got {cv_std.shape}")
        needed = max(row_steps, self.history_steps)
        if history_boxes.shape[1] < needed or t != len(self.temperature):
            raise DronecastError(f"the fused row needs at least {needed} history boxes and its {len(self.temperature)} "
                                 f"forecast steps, got {history_boxes.shape[1]} and {t}")

    def apply(self, history_boxes: np.ndarray, history_t_s: np.ndarray, mean: np.ndarray, cv_std: np.ndarray
              ) -> np.ndarray:
        """The calibrated std [B,T,4] of forecasts ``mean`` [B,T,4] from history [B,S,4], [B,S] (float64,
        normalized; s), the CV filter's std [B,T,4] its base."""
        std = np.empty_like(mean)
        spread_kernel(history_boxes, history_t_s, mean, np.ascontiguousarray(cv_std, np.float64),
                      self.history_steps, self.shift, self.scale, *self.layers, self.temperature,
                      self.empirical_std, self.floor, LOG_FACTOR_BOUND, std)
        return std


@numba.njit(cache=True, inline="always")
def _dense_layer(x, w_t, bias, out, relu):
    """out = bias + x @ w_t (ReLU'd when asked); x [n], w_t [n, m] → out [m]."""
    out[:] = bias
    for i in range(w_t.shape[0]):
        xi = x[i]
        if xi != 0.0:
            for j in range(w_t.shape[1]):
                out[j] += xi * w_t[i, j]
    if relu:
        for j in range(out.shape[0]):
            out[j] = max(out[j], 0.0)


@numba.njit(cache=True)
def _history_features(boxes, t, steps, out):
    """φ_h [5·steps]: the last ``steps`` boxes minus the last box, each with its time minus the last time."""
    s = boxes.shape[0]
    for k in range(steps):
        j = s - steps + k
        for c in range(4):
            out[5 * k + c] = boxes[j, c] - boxes[s - 1, c]
        out[5 * k + 4] = t[j] - t[s - 1]


@numba.njit(cache=True)
def _state_features(pos, vel, out):
    """FS [8]: centre mapped to [−1, 1], size, velocities (as filter_state_features)."""
    for c in range(4):
        out[c] = 2.0 * pos[c] - 1.0 if c < 2 else pos[c]
        out[4 + c] = vel[c]


@numba.njit(cache=True)
def rollout_kernel(boxes, t, future, state, image_code, steps, h_shift, h_scale, s_shift, s_scale, low, high,
                   hw1, hb1, hw2, hb2, w_ctx, w_step, b_head, w_out, b_out, margin, range_floor, mean, abstained):
    """Write the residual rollout's boxes ``mean`` [B,T,4] and the range guard's ``abstained`` [B] for
    history ``boxes`` [B,S,4] and times ``t`` [B,S] (float64, normalized; s), ``future`` times [T] (s
    after the last box), the CV filter's final ``state`` [B,4,2], a CNN row's ``image_code`` [B,C] (C = 0
    otherwise), the row's φ_h over its last ``steps`` boxes, its standardizations, range bounds and
    weights, as :meth:`FusedRow.forecast` passes them."""
    n, n_future = boxes.shape[0], future.shape[0]
    two_layers = w_out.shape[0] > 0  # mlp, cnn: a hidden layer; linear: none
    phi, fs, x_k = np.empty(5 * steps), np.empty(8), np.empty(8)
    history_hidden = np.empty(hw1.shape[1])
    history = np.empty(hw2.shape[1])
    context = np.empty(w_ctx.shape[0])
    pre, hidden = np.empty(w_ctx.shape[1]), np.empty(w_ctx.shape[1])
    acc, pos, vel = np.empty(4), np.empty(4), np.empty(4)
    for i in range(n):
        _history_features(boxes[i], t[i], steps, phi)
        pos[:] = state[i, :, 0]
        vel[:] = state[i, :, 1]
        _state_features(pos, vel, fs)
        # the range guard: φ_h and FS (not the box's position and size) within the training range + slack
        outside = False
        for f in range(5 * steps + 8):
            if 5 * steps <= f < 5 * steps + 4:
                continue
            value = phi[f] if f < 5 * steps else fs[f - 5 * steps]
            slack = margin * (high[f] - low[f]) + range_floor
            if value < low[f] - slack or value > high[f] + slack:
                outside = True
        abstained[i] = outside
        keep = 0.0 if outside else 1.0
        for c in range(8):
            fs[c] = (fs[c] - s_shift[c]) / s_scale[c]
        if two_layers:
            for f in range(5 * steps):
                phi[f] = (phi[f] - h_shift[f]) / h_scale[f]
            _dense_layer(phi, hw1, hb1, history_hidden, True)
            _dense_layer(history_hidden, hw2, hb2, history, True)
            context[: history.shape[0]] = history
            context[history.shape[0] : history.shape[0] + 8] = fs
            context[history.shape[0] + 8 :] = image_code[i]  # a CNN row's image encoding, else nothing
        else:
            context[0], context[1], context[2], context[3] = fs[0], fs[1], fs[4], fs[5]
        _dense_layer(context, w_ctx, b_head, pre, False)
        previous = 0.0
        for k in range(n_future):
            dt = future[k] - previous
            previous = future[k]
            _state_features(pos, vel, x_k)
            hidden[:] = pre
            for f in range(9):
                value = (x_k[f] - s_shift[f]) / s_scale[f] if f < 8 else dt
                for j in range(hidden.shape[0]):
                    hidden[j] += value * w_step[f, j]
            if two_layers:
                for j in range(hidden.shape[0]):
                    hidden[j] = max(hidden[j], 0.0)
                _dense_layer(hidden, w_out, b_out, acc, False)
            else:
                acc[:] = hidden
            for c in range(4):
                a = acc[c] * keep
                pos[c] = min(max(pos[c] + vel[c] * dt + 0.5 * a * dt * dt, 0.0), 1.0)
                vel[c] = vel[c] + a * dt
                mean[i, k, c] = pos[c]


@numba.njit(cache=True)
def spread_kernel(boxes, t, mean, cv_std, scale_steps, sc_shift, sc_scale, sw1, sb1, sw2, sb2, sw3, sb3,
                  temperature, empirical, floor, bound, std):
    """Write ``std`` [B,T,4]: the scale head on [φ_h, the forecast's offsets from the last box, log of the
    CV std] for history ``boxes`` [B,S,4], ``t`` [B,S] (normalized; s), forecasts ``mean`` [B,T,4] and the
    CV filter's ``cv_std`` [B,T,4], then the calibration (temperature, empirical std, floor), as
    :meth:`FusedSpread.apply` passes them."""
    n, n_future = mean.shape[0], mean.shape[1]
    features = np.empty(sc_shift.shape[0])
    layer1, layer2, factors = np.empty(sw1.shape[1]), np.empty(sw2.shape[1]), np.empty(sw3.shape[1])
    phi_scale = np.empty(5 * scale_steps)
    for i in range(n):
        _history_features(boxes[i], t[i], scale_steps, phi_scale)
        width = 5 * scale_steps
        features[:width] = phi_scale
        last = boxes[i, boxes.shape[1] - 1]
        for k in range(n_future):
            for c in range(4):
                features[width + 4 * k + c] = mean[i, k, c] - last[c]
                features[width + 4 * n_future + 4 * k + c] = np.log(cv_std[i, k, c])
        for f in range(features.shape[0]):
            features[f] = (features[f] - sc_shift[f]) / sc_scale[f]
        _dense_layer(features, sw1, sb1, layer1, True)
        _dense_layer(layer1, sw2, sb2, layer2, True)
        _dense_layer(layer2, sw3, sb3, factors, False)
        for k in range(n_future):
            for c in range(4):
                spread = cv_std[i, k, c] * np.exp(bound * np.tanh(factors[4 * k + c] / bound))
                if np.isnan(spread):
                    spread = empirical[k, c]
                std[i, k, c] = max(spread * temperature[k, c], floor[c])
