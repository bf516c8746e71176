//! Image kernels: resizing, undistortion, pyramids, gradients (pure numerics, no I/O).
