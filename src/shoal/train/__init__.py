"""Training: the runner (a short loop over any learner, either team) and the curriculum."""
