"""The only place that converts between ROS 2 messages (rclpy types) and NumPy arrays / lapnav models.

Every function takes or returns rclpy message objects (sensor_msgs, geometry_msgs, nav_msgs, stereo_msgs).
Bags are read and written as the same rclpy messages (lapnav_ros.bags serialises with rclpy), so nothing
else needs a second flavour of message.
"""

from .camera_info import camera_info_to_model, model_to_camera_info, stereo_from_infos  # noqa: F401
from .diagnostics import diagnostics_to_dict, make_diagnostics  # noqa: F401
from .disparity import array_to_disparity, disparity_to_array  # noqa: F401
from .errors import AdapterError, CameraInfoError, EncodingError, SizeError  # noqa: F401
from .image import array_to_image, image_to_array, image_to_mono, image_to_pixels, image_to_rgb  # noqa: F401
from .pointcloud import array_to_pointcloud, pointcloud_to_array, pointcloud_to_xyz, xyz_to_pointcloud  # noqa: F401
from .pose import matrices_to_path, matrix_to_pose_stamped, path_to_matrices, pose_stamped_to_matrix  # noqa: F401
from .stamps import sec_to_stamp, stamp_to_sec  # noqa: F401
from .tf import make_tf_message, matrix_to_transform_stamped, transform_stamped_to_matrix  # noqa: F401
