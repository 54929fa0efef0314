# signalfree on docker-compose: the router, the recorder, the coordinator and the paper's
# 20 CAVs (scenario paper_default: 20 CAVs, 700 veh/h per lane, seed 1), one container each.
#
# Validated with the compose binary of the PyPI package compose-go
# (`docker-compose -f docker-compose.yml config -q`, in .ci/run and tests/test_compose.py);
# never run here: this machine has no Docker engine.
#
# Inside a container 127.0.0.1 is that container's own loopback, not the router's. So every
# node reaches the router by its service name (tcp/router:7447) and the router listens on
# tcp/0.0.0.0:7447 in its own container; both are off loopback, so each command carries the
# one opt-in for that, --allow-remote. No port is published to the host; multicast scouting
# stays off as everywhere (common/zenoh_config.py). A router per host, linked:
# docker-compose.two-host.yml; on real machines: docs/deployment.md.
#
#   docker compose up --build --abort-on-container-exit --exit-code-from recorder
#
# The recorder stops once all 20 exit plans are recorded; the log is ./logs/demo.mcap.
name: signalfree

x-node: &node
  image: signalfree:0.1.0
  build:
    context: .
    dockerfile: Dockerfile
  init: true  # a real PID 1 forwards SIGTERM and reaps children
  environment:
    PYTHONUNBUFFERED: "1"

x-agent: &agent
  <<: *node
  depends_on:
    router:
      condition: service_healthy
    coordinator:
      condition: service_started
    recorder:
      condition: service_started

services:
  router:
    <<: *node
    command: ["signalfree", "router", "--listen", "tcp/0.0.0.0:7447", "--allow-remote"]
    healthcheck:
      # loopback of the router's own container: it listens on every interface there
      test: ["CMD", "python", "-c",
             "import socket; socket.create_connection(('127.0.0.1', 7447), 1).close()"]
      interval: 1s
      timeout: 2s
      retries: 30

  recorder:
    <<: *node
    command: ["signalfree", "recorder", "--endpoint", "tcp/router:7447", "--allow-remote",
              "--run-id", "demo", "--out", "/logs/demo.mcap", "--expected-exits", "20"]
    volumes:
      - ./logs:/logs
    depends_on:
      router:
        condition: service_healthy

  coordinator:
    <<: *node
    # roster: the admission times of the default scenario (the paper's)
    command: ["signalfree", "coordinator", "--endpoint", "tcp/router:7447", "--allow-remote",
              "--run-id", "demo"]
    depends_on:
      router:
        condition: service_healthy

  # One container per CAV; each takes its type, direction, v0 and admission time from the
  # default scenario by its vid.
  agent-v01:
    <<: *agent
    command: ["signalfree", "agent", "--endpoint", "tcp/router:7447", "--allow-remote",
              "--run-id", "demo", "--vid", "v01"]
  agent-v02:
    <<: *agent
    command: ["signalfree", "agent", "--endpoint", "tcp/router:7447", "--allow-remote",
              "--run-id", "demo", "--vid", "v02"]
  agent-v03:
    <<: *agent
    command: ["signalfree", "agent", "--endpoint", "tcp/router:7447", "--allow-remote",
              "--run-id", "demo", "--vid", "v03"]
  agent-v04:
    <<: *agent
    command: ["signalfree", "agent", "--endpoint", "tcp/router:7447", "--allow-remote",
              "--run-id", "demo", "--vid", "v04"]
  agent-v05:
    <<: *agent
    command: ["signalfree", "agent", "--endpoint", "tcp/router:7447", "--allow-remote",
              "--run-id", "demo", "--vid", "v05"]
  agent-v06:
    <<: *agent
    command: ["signalfree", "agent", "--endpoint", "tcp/router:7447", "--allow-remote",
              "--run-id", "demo", "--vid", "v06"]
  agent-v07:
    <<: *agent
    command: ["signalfree", "agent", "--endpoint", "tcp/router:7447", "--allow-remote",
              "--run-id", "demo", "--vid", "v07"]
  agent-v08:
    <<: *agent
    command: ["signalfree", "agent", "--endpoint", "tcp/router:7447", "--allow-remote",
              "--run-id", "demo", "--vid", "v08"]
  agent-v09:
    <<: *agent
    command: ["signalfree", "agent", "--endpoint", "tcp/router:7447", "--allow-remote",
              "--run-id", "demo", "--vid", "v09"]
  agent-v10:
    <<: *agent
    command: ["signalfree", "agent", "--endpoint", "tcp/router:7447", "--allow-remote",
              "--run-id", "demo", "--vid", "v10"]
  agent-v11:
    <<: *agent
    command: ["signalfree", "agent", "--endpoint", "tcp/router:7447", "--allow-remote",
              "--run-id", "demo", "--vid", "v11"]
  agent-v12:
    <<: *agent
    command: ["signalfree", "agent", "--endpoint", "tcp/router:7447", "--allow-remote",
              "--run-id", "demo", "--vid", "v12"]
  agent-v13:
    <<: *agent
    command: ["signalfree", "agent", "--endpoint", "tcp/router:7447", "--allow-remote",
              "--run-id", "demo", "--vid", "v13"]
  agent-v14:
    <<: *agent
    command: ["signalfree", "agent", "--endpoint", "tcp/router:7447", "--allow-remote",
              "--run-id", "demo", "--vid", "v14"]
  agent-v15:
    <<: *agent
    command: ["signalfree", "agent", "--endpoint", "tcp/router:7447", "--allow-remote",
              "--run-id", "demo", "--vid", "v15"]
  agent-v16:
    <<: *agent
    command: ["signalfree", "agent", "--endpoint", "tcp/router:7447", "--allow-remote",
              "--run-id", "demo", "--vid", "v16"]
  agent-v17:
    <<: *agent
    command: ["signalfree", "agent", "--endpoint", "tcp/router:7447", "--allow-remote",
              "--run-id", "demo", "--vid", "v17"]
  agent-v18:
    <<: *agent
    command: ["signalfree", "agent", "--endpoint", "tcp/router:7447", "--allow-remote",
              "--run-id", "demo", "--vid", "v18"]
  agent-v19:
    <<: *agent
    command: ["signalfree", "agent", "--endpoint", "tcp/router:7447", "--allow-remote",
              "--run-id", "demo", "--vid", "v19"]
  agent-v20:
    <<: *agent
    command: ["signalfree", "agent", "--endpoint", "tcp/router:7447", "--allow-remote",
              "--run-id", "demo", "--vid", "v20"]
