"""TD-MPC2-style victim: world model, MPPI planner, agent, online trainer, checkpoint I/O."""
