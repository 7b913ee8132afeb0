"""`StageContext` and `Progress` live in `peghole_cli.stages.context` (beside the stages).

Re-exported here for the pipeline's callers.
"""

from peghole_cli.stages.context import Progress, StageContext

__all__ = ["Progress", "StageContext"]
