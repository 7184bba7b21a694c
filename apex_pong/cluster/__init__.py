"""The compose cluster beside ``deploy/``: Redis, a Ray head, W Ray workers, Prometheus and
Grafana, brought up, inspected and taken down with ``docker compose`` (``apex-pong cluster``).

- :mod:`~apex_pong.cluster.settings`: what a cluster is asked for (:class:`ClusterSpec`: actors,
  workers, CPUs, published ports, the training run's options) and the ``.env`` file that
  ``docker-compose.yml`` reads, with the secrets made on first use.
- :mod:`~apex_pong.cluster.compose`: the compose project (:func:`open_project`), ``up`` (wait
  for health, say where the UIs are), ``containers``, ``logs`` and ``down``.
- :mod:`~apex_pong.cluster.exposure`: loopback addresses and the warning when a service without
  authentication is published beyond them (also ``apex-pong train --metrics-host``).
"""
