"""Converters from the datasets' raw layouts to a cues3d scene folder (``docs/datasets.md``): one module per
dataset (``scannet``, ``replica``, ``scannetpp``), their shared label sets, camera helpers and writers in ``common``."""

from cues3d_ns.data.convert.common import DatasetError  # noqa: F401
from cues3d_ns.data.convert.replica import convert_replica  # noqa: F401
from cues3d_ns.data.convert.scannet import convert_scannet  # noqa: F401
from cues3d_ns.data.convert.scannetpp import convert_scannetpp  # noqa: F401
