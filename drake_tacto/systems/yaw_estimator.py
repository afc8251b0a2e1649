"""Online in-hand yaw estimation inside the simulation (thesis chapter 2, deployed).

:class:`FeatureWindow` keeps the recent samples of every module's streams (discrete state,
one update per sensor period) and builds, for the latest camera tick, exactly the window
that the offline pipeline builds (:mod:`drake_tacto.learning.pose.align`: rows on the
reference module's barometer clock, every stream taken at its closest sample, the row at
the label time plus the window − 1 previous rows). A
:class:`~drake_tacto.systems.policy.LearnedPolicySystem` evaluates the trained model on
that window at the camera rate. The estimate lags the label time by ``lag_s`` so that the
samples closest to it (which may come after it) have arrived.
"""

import math

import numpy as np
import torch
from pydrake.systems.framework import BasicVector, Context, DiagramBuilder, LeafSystem, OutputPort

from drake_tacto.learning.pose.align import nearest_index
from drake_tacto.systems.blocks import BlockLayout
from drake_tacto.systems.policy import LearnedPolicySystem


class FeatureWindow(LeafSystem):
    """The aligned feature window [window × 10·n_modules] ending at the latest camera tick.

    .. pydrake_system::

        name: FeatureWindow
        input_ports:
        - marg_samples
        - baro_samples
        output_ports:
        - window
        - label_t_s

    Features per module: barometer counts, acc (3) [m/s²], gyro (3) [rad/s], mag (3) [gauss].
    Before enough rows exist the window repeats its oldest available row.
    """

    def __init__(self, *, marg_layout: BlockLayout, baro_layout: BlockLayout,
                 update_period_s: float, window: int, label_rate_hz: float = 29.95,
                 lag_s: float = 0.05, history_s: float = 0.5, reference_module: int = 0) -> None:
        super().__init__()
        self.n = marg_layout.n_modules
        self.window, self.rate, self.lag = int(window), float(label_rate_hz), float(lag_s)
        self.ref = int(reference_module)
        self.marg_layout, self.baro_layout = marg_layout, baro_layout
        per_update = max(1, round(history_s / update_period_s))
        self.hm = per_update * marg_layout.max_samples
        self.hb = per_update * baro_layout.max_samples
        if self.hb < 2 * self.window:
            raise ValueError(f"history_s={history_s} keeps too few barometer samples for a "
                             f"window of {window} rows")
        self.DeclareVectorInputPort("marg_samples", marg_layout.size)
        self.DeclareVectorInputPort("baro_samples", baro_layout.size)
        self._marg = self.DeclareDiscreteState(np.full(self.n * self.hm * 10, np.nan))
        self._baro = self.DeclareDiscreteState(np.full(self.n * self.hb * 3, np.nan))
        self.DeclarePeriodicDiscreteUpdateEvent(update_period_s, 0.0, self._update)
        size = self.window * 10 * self.n
        self.DeclareVectorOutputPort("window", BasicVector(size), self._calc_window,
                                     prerequisites_of_calc={self.all_state_ticket(),
                                                            self.time_ticket()})
        self.DeclareVectorOutputPort("label_t_s", 1, lambda c, o: o.SetAtIndex(
            0, self.label_time(c.get_time())), prerequisites_of_calc={self.time_ticket()})

    def label_time(self, t: float) -> float:
        """The camera tick [s] whose window is output at time ``t``."""
        return math.floor(max(t - self.lag, 0.0) * self.rate + 1e-9) / self.rate

    def _update(self, context: Context, discrete_state: object) -> None:
        for index, port, layout, h in ((self._marg, 0, self.marg_layout, self.hm),
                                       (self._baro, 1, self.baro_layout, self.hb)):
            counts, data = layout.unpack(self.get_input_port(port).Eval(context))
            ch = layout.n_channels
            buf = context.get_discrete_state(index).value().reshape(self.n, h, ch).copy()
            for m in range(self.n):
                new = data[m, : counts[m]]
                if len(new):
                    buf[m] = np.concatenate([buf[m], new])[-h:]
            discrete_state.get_mutable_vector(index).SetFromVector(buf.ravel())

    def _streams(self, context: Context) -> tuple[list[np.ndarray], list[np.ndarray]]:
        marg = context.get_discrete_state(self._marg).value().reshape(self.n, self.hm, 10)
        baro = context.get_discrete_state(self._baro).value().reshape(self.n, self.hb, 3)
        return ([m[np.isfinite(m[:, 0])] for m in marg], [b[np.isfinite(b[:, 0])] for b in baro])

    def _calc_window(self, context: Context, output: BasicVector) -> None:
        output.SetFromVector(self.window_at(context).ravel())

    def window_at(self, context: Context) -> np.ndarray:
        """The (window, 10·n) feature window for the current label time."""
        marg, baro = self._streams(context)
        if any(len(b) == 0 for b in baro) or any(len(m) == 0 for m in marg):
            return np.zeros((self.window, 10 * self.n))
        t_rows = baro[self.ref][:, 0]
        label = nearest_index(t_rows, np.array([self.label_time(context.get_time())]))[0]
        rows = t_rows[np.clip(np.arange(label - self.window + 1, label + 1), 0, None)]
        columns = []
        for m in range(self.n):
            b = nearest_index(baro[m][:, 0], rows)
            k = nearest_index(marg[m][:, 0], rows)
            columns.append(np.column_stack([baro[m][b, 1], marg[m][k, 1:10]]))
        return np.hstack(columns)


class _ModelNetwork:
    """A trained yaw model as a network callable: float32 windows → yaw [rad]."""

    def __init__(self, model: object, window: int, n_features: int) -> None:
        self.model, self.shape = model, (window, n_features)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        windows = x.detach().cpu().double().numpy().reshape(-1, *self.shape)
        return torch.as_tensor(self.model.predict(windows)).reshape(-1, 1)


def add_online_yaw_estimator(builder: DiagramBuilder, marg_samples: OutputPort,
                             baro_samples: OutputPort, *, model: object, sensors: object,
                             label_rate_hz: float = 29.95, lag_s: float | None = None,
                             reference_module: int = 0,
                             ) -> tuple[FeatureWindow, LearnedPolicySystem]:
    """Wire :class:`FeatureWindow` and the model (in a LearnedPolicySystem) to the streams.

    ``model`` is a trained :class:`~drake_tacto.learning.pose.models.YawModel`; ``sensors``
    the scene's :class:`~drake_tacto.systems.tactile.TactileSensorBank`. The policy's
    ``action`` output is the yaw estimate [rad] for the window's label time, ``lag_s``
    (default: two sensor periods + 10 ms) behind the simulation time. ``reference_module``:
    the module whose barometer samples define the rows, as in the model's training
    alignment (:func:`~drake_tacto.learning.pose.models.stored_alignment`).
    """
    window = model.spec.window
    n_features = model.spec.n_features
    if lag_s is None:  # the block holding a label's nearest samples reaches the window later
        lag_s = 2.0 * sensors.update_period_s + 0.01
    if n_features != 10 * sensors.marg_layout.n_modules:
        raise ValueError(f"the model takes {n_features} features; the scene's "
                         f"{sensors.marg_layout.n_modules} modules give "
                         f"{10 * sensors.marg_layout.n_modules}")
    features = builder.AddNamedSystem("yaw.features", FeatureWindow(
        marg_layout=sensors.marg_layout, baro_layout=sensors.baro_layout,
        update_period_s=sensors.update_period_s, window=window, label_rate_hz=label_rate_hz,
        lag_s=lag_s, reference_module=reference_module))
    builder.Connect(marg_samples, features.get_input_port(0))
    builder.Connect(baro_samples, features.get_input_port(1))
    policy = builder.AddNamedSystem("yaw.estimator", LearnedPolicySystem(
        network=_ModelNetwork(model, window, n_features), observation_size=window * n_features,
        output_size=1, update_period_s=1.0 / label_rate_hz))
    builder.Connect(features.GetOutputPort("window"), policy.GetInputPort("observation"))
    return features, policy
