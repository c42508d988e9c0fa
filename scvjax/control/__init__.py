"""Controller families behind one interface (control_law): the RBF adaptive SMC (smc, rbf; eqs. 17-37), LQR (lqr, riccati), PID; presets and gains files."""
