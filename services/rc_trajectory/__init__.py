"""RC trajectory: B-spline filters, periodic control points, FIR interpolator, repetitive update."""

from services.rc_trajectory.bspline import BSplineFilter as BSplineFilter
from services.rc_trajectory.bspline import FirApproximation as FirApproximation
from services.rc_trajectory.bspline import fir_approximation_error as fir_approximation_error
from services.rc_trajectory.bspline import fir_coefficients as fir_coefficients
from services.rc_trajectory.bspline import fir_coefficients_exact as fir_coefficients_exact
from services.rc_trajectory.bspline import generate as generate
from services.rc_trajectory.bspline import interpolation_fir as interpolation_fir
from services.rc_trajectory.bspline import periodic_control_points as periodic_control_points
from services.rc_trajectory.bspline import smallest_r as smallest_r
from services.rc_trajectory.repetitive import CycleStats as CycleStats
from services.rc_trajectory.repetitive import KnotUpdate as KnotUpdate
from services.rc_trajectory.repetitive import RepetitiveUpdater as RepetitiveUpdater
from services.rc_trajectory.repetitive import StabilityReport as StabilityReport
from services.rc_trajectory.repetitive import stability_from_response as stability_from_response
from services.rc_trajectory.repetitive import (
    stability_from_transfer_function as stability_from_transfer_function,
)
from services.rc_trajectory.streamer import StreamerConfig as StreamerConfig
from services.rc_trajectory.streamer import TrajectoryStreamer as TrajectoryStreamer
from services.rc_trajectory.streamer import default_via_points as default_via_points
