"""MCAP recordings of hosm_ros runs, in the layout rosbag2 writes and reads (no ROS needed).

* :mod:`~hosm_ros.bag.schema`: ``ros2msg`` schema text from the installed ``.msg`` files;
* :mod:`~hosm_ros.bag.writer`: :class:`BagWriter`, for CDR bytes rclpy serialized;
* :mod:`~hosm_ros.bag.reader`: :func:`read_bag`, :func:`read_metadata`,
  :func:`signals_from_bag` (the per-sample arrays the metrics take);
* :mod:`~hosm_ros.bag.optional`: the modules only some uses need (``mcap_ros2`` to
  decode, ``zstandard``/``lz4`` for compressed chunks), imported on first use. Writing
  needs only ``mcap``.

The ``bag_recorder`` node (:mod:`hosm_ros.nodes.bag_recorder`) records the live topics
with it.
"""

from .optional import MissingModuleError
from .reader import (
    DEFAULT_TOPICS,
    BagReadError,
    decoder_factory,
    read_bag,
    read_metadata,
    sample_from_cdr,
    signals_from_bag,
    time_from_cdr,
)
from .schema import SchemaNotFoundError, has_header_and_sample, message_definition
from .writer import (
    CHUNK_SIZE,
    MAX_CHUNK_AGE_S,
    BagWriter,
    CompressionType,
    QosProfile,
    qos_profiles_yaml,
)

__all__ = [
    "BagReadError",
    "BagWriter",
    "CHUNK_SIZE",
    "CompressionType",
    "DEFAULT_TOPICS",
    "MAX_CHUNK_AGE_S",
    "MissingModuleError",
    "QosProfile",
    "SchemaNotFoundError",
    "decoder_factory",
    "has_header_and_sample",
    "message_definition",
    "qos_profiles_yaml",
    "read_bag",
    "read_metadata",
    "sample_from_cdr",
    "signals_from_bag",
    "time_from_cdr",
]
