"""The whole simulated stack: lock-step and real-time runners, metrics, Table II."""
