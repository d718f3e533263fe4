"""lapnav_ros: ROS 2 nodes, bag tools and command line around the ROS-free core in ``lapnav``."""

from .blas_threads import limit as _limit_blas_threads

_limit_blas_threads()  # before NumPy loads OpenBLAS (lapnav_ros/blas_threads.py)
