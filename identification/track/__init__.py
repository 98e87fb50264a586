"""In service: tracking each actuator's parameters along its flight records against its fleet (issue 39).

The room: :mod:`~identification.track.filter` (the estimator: an iterated extended Kalman filter on
the parameters, its drift models and alarms), :mod:`~identification.track.file` (the track file) and
:mod:`~identification.track.run` (the sequence of records through the model, and its files).
"""

from identification.track.file import DISTRIBUTIONS, Record, Track, Tracked, TrackError, load_track
from identification.track.filter import (
    DRIFTS,
    REACH,
    Drift,
    Update,
    band_alarm,
    forecast,
    initial_state,
    limit_alarm,
    normal_quantile,
    predict,
    record_evaluator,
    trend_index,
    update,
)
from identification.track.run import (
    TrackResult,
    band,
    plot_track,
    run_track,
    si_estimate,
    track_json,
    write_track_outputs,
)

__all__ = ["DISTRIBUTIONS", "DRIFTS", "REACH", "Drift", "Record", "Track", "TrackError", "TrackResult", "Tracked",
           "Update", "band", "band_alarm", "forecast", "initial_state", "limit_alarm", "load_track", "normal_quantile", "plot_track", "predict",
           "record_evaluator", "run_track", "si_estimate", "track_json", "trend_index", "update", "write_track_outputs"]
