"""Data: KITTI-layout loader, semi-real / synthetic sensor generator, training windows."""
