//! Geometry kernels: SE(3)/Sim(3) Lie groups, Umeyama alignment, trajectory error.
