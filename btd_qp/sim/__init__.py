"""The section-VI simulation: world, sensing, control loop, metrics, pictures, Monte Carlo."""
