"""``batloc serve``: the cell service (warm kernels, prepared module types, views as the table turns).

:mod:`.core` holds the logic (no network code); :mod:`.http` (FastAPI) and :mod:`.opcua`
(asyncua) are thin layers over it. See docs/service.md.
"""
from .core import (
                   Busy,
                   Conflict,
                   Gone,
                   Job,
                   ModuleStore,
                   ModuleType,
                   NotFound,
                   Service,
                   ServiceError,
                   ServiceLimits,
                   TooLarge,
                   Unprocessable,
                   run_localization,
                   streaming_available,
)

__all__ = ["Service", "ServiceLimits", "ServiceError", "NotFound", "Conflict", "Gone", "Busy", "TooLarge",
           "Unprocessable", "Job", "ModuleStore", "ModuleType", "run_localization", "streaming_available"]
