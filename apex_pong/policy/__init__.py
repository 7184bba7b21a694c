"""A trained run's greedy policy, apart from the trainer that made it.

- :mod:`~apex_pong.policy.contract`: what a receiver must feed the policy (its observation
  contract) and the file formats it is exported as; no torch.
- :mod:`~apex_pong.policy.greedy`: ``load_policy(run)``, a :class:`GreedyPolicy` (noisy nets on
  their mean weights) whose ``act(obs)`` gives the greedy action.
- :mod:`~apex_pong.policy.export`: ``export_policy(run, out, fmt)``, the policy as one ONNX or
  TorchScript file with its contract beside it.
- :mod:`~apex_pong.policy.evaluate`: ``evaluate_checkpoint(run, ...)``, greedy games of a
  checkpoint (on its own env or another), and a video of one.
"""
