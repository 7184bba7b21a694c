# Unit tests of rules.yml: `promtool test rules deploy/prometheus/rules_test.yml`
# (run by tests/integration/test_prometheus.py).
rule_files:
  - rules.yml
evaluation_interval: 1m

tests:
  - name: recording rules sum actors per run
    interval: 1m
    input_series:
      - series: 'apex_actor_env_steps_total{run="r",algo="dqn",actor="0"}'
        values: '0+600x10'          # 10 steps/s
      - series: 'apex_actor_env_steps_total{run="r",algo="dqn",actor="1"}'
        values: '0+1200x10'         # 20 steps/s
      - series: 'apex_learner_updates_total{run="r",algo="dqn"}'
        values: '0+300x10'          # 5 updates/s
      - series: 'apex_replay_inserts_total{run="r",algo="dqn"}'
        values: '0+1800x10'
      - series: 'apex_replay_samples_total{run="r",algo="dqn"}'
        values: '0+7200x10'
    promql_expr_test:
      - expr: run:apex_actor_env_steps:rate1m
        eval_time: 5m
        exp_samples:
          - labels: 'run:apex_actor_env_steps:rate1m{run="r",algo="dqn"}'
            value: 30
      - expr: run:apex_learner_updates:rate1m
        eval_time: 5m
        exp_samples:
          - labels: 'run:apex_learner_updates:rate1m{run="r",algo="dqn"}'
            value: 5
      - expr: run:apex_replay_samples_per_insert:rate5m
        eval_time: 8m
        exp_samples:
          - labels: 'run:apex_replay_samples_per_insert:rate5m{run="r",algo="dqn"}'
            value: 4

  - name: stalled learner and actors alert, a working run does not
    interval: 1m
    input_series:
      - series: 'apex_learner_updates_total{run="stuck",algo="dqn"}'
        values: '0+10x5 50x20'      # stops after 5 minutes
      - series: 'apex_learner_updates_total{run="fine",algo="dqn"}'
        values: '0+10x25'
      - series: 'apex_episodes_total{run="stuck",algo="dqn",actor="0"}'
        values: '0+1x5 5x25'
      - series: 'apex_episodes_total{run="fine",algo="dqn",actor="0"}'
        values: '0+1x30'
    alert_rule_test:
      - eval_time: 10m
        alertname: ApexNoLearnerUpdates
        exp_alerts: []
      - eval_time: 17m
        alertname: ApexNoLearnerUpdates
        exp_alerts:
          - exp_labels:
              severity: warning
              run: stuck
            exp_annotations:
              summary: "run stuck: no learner updates for 10 minutes"
              description: "apex_learner_updates_total has not moved; check replay size and the learner."
      - eval_time: 22m
        alertname: ApexNoEpisodes
        exp_alerts:
          - exp_labels:
              severity: warning
              run: stuck
            exp_annotations:
              summary: "run stuck: no episodes for 15 minutes"
              description: "apex_episodes_total has not moved for any actor."

  - name: exporter down
    interval: 1m
    input_series:
      - series: 'up{job="apex-pong",instance="ray-head:8000"}'
        values: '1 1 0 0 0 0'
    alert_rule_test:
      - eval_time: 2m
        alertname: ApexExporterDown
        exp_alerts: []
      - eval_time: 4m
        alertname: ApexExporterDown
        exp_alerts:
          - exp_labels:
              severity: critical
              job: apex-pong
              instance: ray-head:8000
            exp_annotations:
              summary: "apex-pong exporter ray-head:8000 is down"
              description: "Prometheus cannot scrape the trainer's /metrics: the run stopped or crashed."

  - name: restart loop
    interval: 1m
    input_series:
      - series: 'apex_actor_restarts_total{run="r",algo="dqn",actor="3"}'
        values: '0 1 2 3 4 5'
    alert_rule_test:
      - eval_time: 5m
        alertname: ApexActorRestarting
        exp_alerts:
          - exp_labels:
              severity: warning
              run: r
              actor: "3"
            exp_annotations:
              summary: "run r: actor 3 restarted more than 3 times in 15m"
              description: "The runner keeps replacing this actor; see the ray-worker logs."
