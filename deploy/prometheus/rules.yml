# Recording rules and alerts for apex-pong. Names follow level:metric:operation.
# The dashboards use the recording rules in their headline stats; tests check that every name a
# dashboard queries is either exported by apex_pong.telemetry (metric_specs.py) or recorded here.
groups:
  - name: apex-pong-recording
    rules:
      - record: run:apex_actor_env_steps:rate1m
        expr: sum by (run, algo) (rate(apex_actor_env_steps_total[1m]))
      - record: run:apex_learner_updates:rate1m
        expr: sum by (run, algo) (rate(apex_learner_updates_total[1m]))
      - record: run:apex_episodes:rate5m
        expr: sum by (run, algo) (rate(apex_episodes_total[5m]))
      - record: run:apex_replay_samples_per_insert:rate5m
        expr: >-
          sum by (run, algo) (rate(apex_replay_samples_total[5m]))
          / sum by (run, algo) (rate(apex_replay_inserts_total[5m]))

  - name: apex-pong-alerts
    rules:
      - alert: ApexExporterDown
        expr: up{job="apex-pong"} == 0
        for: 1m
        labels:
          severity: critical
        annotations:
          summary: "apex-pong exporter {{ $labels.instance }} is down"
          description: "Prometheus cannot scrape the trainer's /metrics: the run stopped or crashed."

      - alert: ApexNoLearnerUpdates
        # The learner applied no update in 10 minutes although its exporter is up (a stalled
        # replay, a rate limiter that never opens, a hung learner).
        expr: sum by (run) (increase(apex_learner_updates_total[10m])) == 0
        for: 1m
        labels:
          severity: warning
        annotations:
          summary: "run {{ $labels.run }}: no learner updates for 10 minutes"
          description: "apex_learner_updates_total has not moved; check replay size and the learner."

      - alert: ApexNoEpisodes
        # No actor finished an episode in 15 minutes: actors stalled or died, or games never end.
        expr: sum by (run) (increase(apex_episodes_total[15m])) == 0
        for: 1m
        labels:
          severity: warning
        annotations:
          summary: "run {{ $labels.run }}: no episodes for 15 minutes"
          description: "apex_episodes_total has not moved for any actor."

      - alert: ApexActorRestarting
        expr: sum by (run, actor) (increase(apex_actor_restarts_total[15m])) > 3
        labels:
          severity: warning
        annotations:
          summary: "run {{ $labels.run }}: actor {{ $labels.actor }} restarted more than 3 times in 15m"
          description: "The runner keeps replacing this actor; see the ray-worker logs."
