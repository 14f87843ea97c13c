//! The double-DQN learner and `learner serve`.
