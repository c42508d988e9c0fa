"""The vehicle and what acts on it: plant (eqs. 1-13), trim, reference (eq. 15), disturbance, servos, sensors, faults."""
