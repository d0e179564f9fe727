"""Learning: one PPO core shared by the meta-policy, the skills and BASE."""
