"""Log every sample of the tactile streams, as the real rig's ROS listener did."""

from dataclasses import dataclass, field

import numpy as np
from pydrake.systems.framework import Context, DiagramBuilder, LeafSystem, OutputPort

from drake_tacto.systems.blocks import BlockLayout


@dataclass
class StreamLog:
    """Samples of one stream of one module: rows of channels, channel 0 the timestamp [s]."""

    rows: list[np.ndarray] = field(default_factory=list)
    last_t: float = -np.inf

    def array(self, n_channels: int) -> np.ndarray:
        return np.concatenate(self.rows) if self.rows else np.empty((0, n_channels))


class SampleLogger(LeafSystem):
    """Collects the sample blocks of the tactile sensors into per-module arrays.

    .. pydrake_system::

        name: SampleLogger
        input_ports:
        - marg_samples
        - baro_samples

    It publishes once per sensor update period and keeps each sample once (a sample is new
    when its timestamp is later than the last one logged for that stream). The log lives in
    this Python object, not in the Context: call :meth:`clear` before reusing it.
    """

    def __init__(self, *, marg_layout: BlockLayout, baro_layout: BlockLayout,
                 period_s: float) -> None:
        super().__init__()
        self.marg_layout, self.baro_layout = marg_layout, baro_layout
        self.DeclareVectorInputPort("marg_samples", marg_layout.size)
        self.DeclareVectorInputPort("baro_samples", baro_layout.size)
        self.DeclarePeriodicPublishEvent(period_s, 0.0, self._publish)
        self.DeclareForcedPublishEvent(self._publish)
        self.clear()

    def clear(self) -> None:
        """Forget every logged sample."""
        n = self.marg_layout.n_modules
        self.marg = [StreamLog() for _ in range(n)]
        self.baro = [StreamLog() for _ in range(n)]

    def _publish(self, context: Context) -> None:
        for port, layout, logs in ((0, self.marg_layout, self.marg),
                                   (1, self.baro_layout, self.baro)):
            counts, data = layout.unpack(self.get_input_port(port).Eval(context))
            for m, log in enumerate(logs):
                rows = data[m, : counts[m]]
                rows = rows[rows[:, 0] > log.last_t]
                if len(rows):
                    log.rows.append(rows.copy())
                    log.last_t = float(rows[-1, 0])

    def marg_array(self, module: int) -> np.ndarray:
        """MARG samples of ``module``: (N, 10) [t_s, acc(3) m/s², gyro(3) rad/s, mag(3) gauss]."""
        return self.marg[module].array(self.marg_layout.n_channels)

    def baro_array(self, module: int) -> np.ndarray:
        """Barometer samples of ``module``: (N, 3) [t_s, counts, pressure_kPa]."""
        return self.baro[module].array(self.baro_layout.n_channels)

    @staticmethod
    def AddToBuilder(builder: DiagramBuilder, marg_samples: OutputPort,
                     baro_samples: OutputPort, *, sensors: object,
                     name: str = "sample_logger") -> "SampleLogger":
        """Add a logger fed by a :class:`~drake_tacto.systems.tactile.TactileSensorBank`'s
        block ports (or the exported ports of a scene Diagram)."""
        logger = builder.AddNamedSystem(name, SampleLogger(
            marg_layout=sensors.marg_layout, baro_layout=sensors.baro_layout,
            period_s=sensors.update_period_s))
        builder.Connect(marg_samples, logger.get_input_port(0))
        builder.Connect(baro_samples, logger.get_input_port(1))
        return logger
