"""Data: the synthetic cross-view world, VIGOR / KITTI / DReSS-D loaders, the target cache."""
