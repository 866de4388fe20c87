"""The paper's verification: the kinematic model against the MuJoCo plant.

* ``comparison.py``: channel metrics, the gate and the verdict (:func:`compare_runs`);
* ``scenarios.py``: the constant-sprocket variants of the paper's cases;
* ``slip_study.py``: how much the slip-aware forward models narrow the gap;
* ``tipover.py``: tip-over angles measured on the plant against the prediction;
* ``soil.py``: the plant's sinkage and gradeability on soils against the closed forms;
"""

from .comparison import (
    ANGULAR_GATE,
    LINEAR_GATE,
    NRMSE_TARGET,
    CaseComparison,
    ChannelMetrics,
    channel_metrics,
    compare_runs,
)
from .scenarios import constant_sprocket_scenario
from .slip_study import SlipStudy, slip_study
from .soil import SoilValidation, validate_soils
from .tipover import TipoverValidation, validate_tipover

__all__ = [
    "ANGULAR_GATE",
    "LINEAR_GATE",
    "NRMSE_TARGET",
    "CaseComparison",
    "ChannelMetrics",
    "SlipStudy",
    "SoilValidation",
    "TipoverValidation",
    "channel_metrics",
    "compare_runs",
    "constant_sprocket_scenario",
    "slip_study",
    "validate_soils",
    "validate_tipover",
]
