"""The run layer both trainers share: a run directory and its lock, checkpoints, records
(episodes, metrics, evaluations, summary), greedy evaluation, fine-tuning sources, and the run
lifecycle that owns a run from its checks to its close."""
