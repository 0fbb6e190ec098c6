"""The Controller (thesis 3.1.4): CMA-ES (`cmaes`), the controller's policy (`policy`), the step-cap
curriculum (`curriculum`), the agent in the real game (`agent`) and the dream it trains in
(`dream`)."""
