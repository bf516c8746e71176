//! 3D Gaussian splatting: CPU reference rasterizer with gradients, losses, Adam, PLY; WGSL twin.
