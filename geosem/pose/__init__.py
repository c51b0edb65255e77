"""Pose solvers: closed-form weighted 2-D Procrustes, fixed-shape RANSAC, pose prediction."""

from geosem.pose.procrustes import weighted_procrustes

__all__ = ["weighted_procrustes"]
