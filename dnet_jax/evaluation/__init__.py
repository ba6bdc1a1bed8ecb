"""Evaluation: the Eigen depth protocol, pose ATE and result files."""
