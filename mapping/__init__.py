"""Online Gaussian Splatting map: keyframes, seeding, rasterizer, worker process, snapshots, PLY I/O."""
