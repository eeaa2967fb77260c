"""Files: every format the product writes (drives as KITTI folders and ROS logs, trajectories,
the result MCAP, point clouds) and the trajectory files it reads back, each written whole or not
at all (``atomic``); and the read-ahead that overlaps reading with computing (``prefetch``)."""
