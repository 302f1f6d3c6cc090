"""What the two drive-owning services share: a library package below both, not a service.

The controller (drive A) and the disturbance (drive B) each command one drive; neither imports the
other, and what both need lives here:

* :mod:`~services.drive.sequencer`: :class:`DriveSequencer`, the master side of the drive's state
  machine (the control word that follows the reported state, fault acknowledge, quick stop);
* :mod:`~services.drive.velocity`: :class:`VelocityEstimator`, velocity from encoder counts;
* :mod:`~services.drive.errors`: their parameter checks (raising :class:`protocols.errors.ConfigError`);
* :mod:`~services.drive.settings`: reading the run's TOML file and its bench part;
* :mod:`~services.drive.feedback`: :class:`FeedbackGate`, each sample stepped once, a repeat answered again;
* :mod:`~services.drive.commands`: the operator's live drive commands (acknowledge, quick-stop, resume);
* :mod:`~services.drive.shutdown`: :func:`serve_then_quick_stop`, the quick stop before a node's session
  closes;
* :mod:`~services.drive.answering`: :class:`AnsweringLoop`, a node loop's set-up, figures and health sync
  around its own answer path.

The sequencer, the estimate and the checks are pure (no bus, no clock, no I/O); the settings read files;
the last four serve the nodes.
"""

from services.drive.sequencer import DriveSequencer as DriveSequencer
from services.drive.velocity import VelocityEstimator as VelocityEstimator
