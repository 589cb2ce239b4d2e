//! Software-in-the-loop drone: the full model of `model::dynamics` plus what the planner
//! leaves out (motor lag, saturation, wind, ground and gate contact). It arrives with its issue.
