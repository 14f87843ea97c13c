//! `actor --count N`: a supervisor of actor processes running the simulator with ε-greedy policies.
