"""`cleanup` lives in `peghole_cli.errors` (the bottom layer, so that stages can use it).

Re-exported here for older callers.
"""

from peghole_cli.errors import cleanup

__all__ = ["cleanup"]
