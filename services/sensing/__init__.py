"""auv-stack."""
