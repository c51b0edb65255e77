"""GeoSem: geometry-semantic constrained BEV learning for satellite-ground localization.

Importing this package never imports torch-npu: ``TORCH_DEVICE_BACKEND_AUTOLOAD=0`` is set
before torch can be imported, so a torch-npu install without CANN cannot break CPU/CUDA use.
"""

import os as _os

_os.environ.setdefault("TORCH_DEVICE_BACKEND_AUTOLOAD", "0")

__version__ = "0.1.0"
