"""SLAM backend: Scan Context loop detection and the gtsam pose graph."""
