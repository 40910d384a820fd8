"""rosbag2-compatible MCAP bags: writer, reader, repair of killed recordings, ``aac-ros bag``.

See :mod:`aac_ros.bag.writer` for the format. None of these modules imports rclpy.
"""
from aac_ros.bag.reader import Bag, BagMessage, format_info, open_bag, read_messages
from aac_ros.bag.repair import RepairReport, repair
from aac_ros.bag.schema import message_definition
from aac_ros.bag.writer import BagWriter, TopicInfo, dump_qos, qos_to_dict

__all__ = ["Bag", "BagMessage", "BagWriter", "RepairReport", "TopicInfo", "dump_qos",
           "format_info", "message_definition", "open_bag", "qos_to_dict", "read_messages",
           "repair"]
