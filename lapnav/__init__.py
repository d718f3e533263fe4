"""lapnav core: stereo depth, surfel fusion, localization, metrics and simulation on plain arrays.

Nothing in this package imports ROS; the nodes in ``lapnav_ros`` are thin shells around it.
"""

__version__ = "0.1.0"
