"""lapnav_ros: ROS 2 nodes, bag tools and command line around the ROS-free core in ``lapnav``."""
