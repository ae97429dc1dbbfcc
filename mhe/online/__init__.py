"""mhe.online: theta frame by frame, from a log or from a live Lab Streaming Layer stream.

* :class:`OnlineEstimator` (``_estimator``): the MHE one frame at a time, with
  its innovation monitor and the settled rows of estimate.csv; the offline
  :func:`mhe.estimate` is this estimator run over the log, so the two give
  the same numbers.
* :func:`stream` (``_stream``, ``pendulum-mhe stream``): the estimator on a
  live LSL marker stream, each estimate published at once and the CSV
  written off the estimating thread (``_writer``); :class:`LatePolicy`: what a
  frame that arrives while others wait gets.
* The LSL marker-stream convention (``_lsl``): :func:`marker_stream_info`,
  :func:`read_layout`, :func:`resolve_marker_stream`, and :func:`replay`
  (``pendulum-mhe replay``), a trial sent as a camera would.

The modules behind this surface are private; ``mhe.stream`` and ``mhe.lsl``,
their paths before this package, still import (:mod:`mhe`).
"""

from ._estimator import OUTPUT_CHANNELS, FrameEstimate, OnlineEstimator
from ._lsl import (
    LINGER_S,
    TIME_LABEL,
    ReplayResult,
    StreamLayout,
    import_pylsl,
    marker_stream_info,
    read_layout,
    replay,
    resolve_marker_stream,
)
from ._stream import NEVER_LATE, LatePolicy, StreamResult, output_stream_info, stream

__all__ = [
    "OnlineEstimator", "FrameEstimate", "OUTPUT_CHANNELS",
    "stream", "StreamResult", "LatePolicy", "NEVER_LATE", "output_stream_info",
    "replay", "ReplayResult", "StreamLayout", "marker_stream_info", "read_layout", "resolve_marker_stream",
    "import_pylsl", "LINGER_S", "TIME_LABEL",
]
