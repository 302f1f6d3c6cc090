"""The paper's experiments (§4): in-process sweeps, their table and figures, and the bandwidth measurement."""

from services.experiments.bandwidth import measure_bandwidth as measure_bandwidth
from services.experiments.report import markdown_table as markdown_table
from services.experiments.report import write_figures as write_figures
from services.experiments.report import write_table as write_table
from services.experiments.sweep import RunOutcome as RunOutcome
from services.experiments.sweep import RunSpec as RunSpec
from services.experiments.sweep import SweepConfig as SweepConfig
from services.experiments.sweep import run_spec as run_spec
from services.experiments.sweep import run_sweep as run_sweep
from services.experiments.sweep import sweep_specs as sweep_specs
