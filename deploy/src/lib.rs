//! The robot side: weight fetch over gRPC, the online planner (paper Algorithm 2), evaluation.
