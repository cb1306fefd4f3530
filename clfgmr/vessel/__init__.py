"""What is about boats: recorded logs, geodesy, preprocessing into demonstrations, poses, and
fit defaults per state (paper section 4).

* :mod:`.log` -- CSV logs in (validated; errors name file, line and column),
* :mod:`.geo` -- lat/lon <-> a local metric frame (UTM on ETRS89 via pyproj), headings,
* :mod:`.prep` -- resampling, smoothing, target, end-point correction, the state layouts,
* :mod:`.poses` -- starts and trajectories between lat/lon + true heading and model states,
* :mod:`.defaults` -- fit defaults per state, :func:`fit_log` and :func:`select_log`,
* :mod:`.zones` -- no-go zones in (GeoJSON or CSV, lat/lon) and their checks against the demos.
"""

from ..state import STATE_KINDS
from .defaults import (
    ARRIVAL_TOLERANCE_M,
    GUIDANCE_DEFAULTS,
    OFF,
    STATE_DEFAULTS,
    attach_log,
    fit_log,
    fit_options_for,
    missed_arrivals,
    model_columns,
    select_log,
)
from .geo import GeoError, LocalFrame, utm_crs_for
from .log import MIN_LOG_SAMPLES, LogColumns, LogLimits, LogTrack, VesselLog, read_log
from .poses import local_frame, needs_heading, start_state, trajectory_table
from .prep import PreparedLog, PrepOptions, data_period, options_for_model, prepare_log
from .zones import DEFAULT_BEAM_M, DEFAULT_MARGIN_M, check_zones, default_clearance, read_no_go

__all__ = [
    "model_columns",
    "STATE_KINDS",
    "STATE_DEFAULTS",
    "GUIDANCE_DEFAULTS",
    "OFF",
    "ARRIVAL_TOLERANCE_M",
    "missed_arrivals",
    "fit_log",
    "attach_log",
    "select_log",
    "fit_options_for",
    "GeoError",
    "LocalFrame",
    "utm_crs_for",
    "MIN_LOG_SAMPLES",
    "LogColumns",
    "LogLimits",
    "LogTrack",
    "VesselLog",
    "read_log",
    "local_frame",
    "needs_heading",
    "start_state",
    "trajectory_table",
    "PreparedLog",
    "PrepOptions",
    "data_period",
    "options_for_model",
    "prepare_log",
    "read_no_go",
    "check_zones",
    "default_clearance",
    "DEFAULT_BEAM_M",
    "DEFAULT_MARGIN_M",
]
