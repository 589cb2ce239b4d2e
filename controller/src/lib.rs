//! Model predictive contouring tracking control (paper Sec. VI): a 100 Hz law with a
//! fixed-size Riccati-based QP and no heap allocation in its loop. It arrives with its issue.
