"""The closed loop: static settings (simconfig), integrators, the lax.scan loop, batch layout, the validated entry points (closed_loop) and metrics."""
