//! Dense bundle adjustment: Jacobians, Schur complement, sparse solve.
