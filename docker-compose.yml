# gridswarm: scenario default, run 'demo', written by `gridswarm deploy` (do not edit: rerun it).
# Build the image with `docker build -t gridswarm .`; create the certificates with
# `gridswarm deploy default --out . --cert-root /certs --certs` (certs/: one key per service).
services:
  router:
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/deploy/router.json5"]
    volumes:
      - ./deploy/router.json5:/deploy/router.json5:ro
      - ./certs/ca.crt:/certs/ca.crt:ro
      - ./certs/router.crt:/certs/router.crt:ro
      - ./certs/router.key:/certs/router.key:ro
    ports: ["7447:7447"]

  recorder:
    image: gridswarm:latest
    command: ["record", "--run", "demo", "--endpoint", "tls/router:7447", "--out", "/runs/run.mcap", "--scenario", "default"]
    environment:
      GS_ZENOH_CONFIG: /deploy/clients/recorder.json5
    volumes:
      - ./deploy/clients/recorder.json5:/deploy/clients/recorder.json5:ro
      - ./certs/ca.crt:/certs/ca.crt:ro
      - ./certs/recorder.crt:/certs/recorder.crt:ro
      - ./certs/recorder.key:/certs/recorder.key:ro
      - ./runs:/runs
    depends_on: [router]

  bridge:
    image: gridswarm:latest
    command: ["bridge", "default", "--run", "demo", "--endpoint", "tls/router:7447", "--mode", "realtime", "--seed", "0"]
    environment:
      GS_ZENOH_CONFIG: /deploy/clients/bridge.json5
    volumes:
      - ./deploy/clients/bridge.json5:/deploy/clients/bridge.json5:ro
      - ./certs/ca.crt:/certs/ca.crt:ro
      - ./certs/bridge.crt:/certs/bridge.crt:ro
      - ./certs/bridge.key:/certs/bridge.key:ro
    depends_on: [router]

  agent-dg1:
    image: gridswarm:latest
    command: ["agent", "default", "--dg", "DG1", "--run", "demo", "--endpoint", "tls/router:7447", "--mode", "realtime"]
    environment:
      GS_ZENOH_CONFIG: /deploy/clients/agent-DG1.json5
    volumes:
      - ./deploy/clients/agent-DG1.json5:/deploy/clients/agent-DG1.json5:ro
      - ./certs/ca.crt:/certs/ca.crt:ro
      - ./certs/agent-DG1.crt:/certs/agent-DG1.crt:ro
      - ./certs/agent-DG1.key:/certs/agent-DG1.key:ro
    depends_on: [router]

  agent-dg2:
    image: gridswarm:latest
    command: ["agent", "default", "--dg", "DG2", "--run", "demo", "--endpoint", "tls/router:7447", "--mode", "realtime"]
    environment:
      GS_ZENOH_CONFIG: /deploy/clients/agent-DG2.json5
    volumes:
      - ./deploy/clients/agent-DG2.json5:/deploy/clients/agent-DG2.json5:ro
      - ./certs/ca.crt:/certs/ca.crt:ro
      - ./certs/agent-DG2.crt:/certs/agent-DG2.crt:ro
      - ./certs/agent-DG2.key:/certs/agent-DG2.key:ro
    depends_on: [router]

  agent-dg3:
    image: gridswarm:latest
    command: ["agent", "default", "--dg", "DG3", "--run", "demo", "--endpoint", "tls/router:7447", "--mode", "realtime"]
    environment:
      GS_ZENOH_CONFIG: /deploy/clients/agent-DG3.json5
    volumes:
      - ./deploy/clients/agent-DG3.json5:/deploy/clients/agent-DG3.json5:ro
      - ./certs/ca.crt:/certs/ca.crt:ro
      - ./certs/agent-DG3.crt:/certs/agent-DG3.crt:ro
      - ./certs/agent-DG3.key:/certs/agent-DG3.key:ro
    depends_on: [router]

  agent-dg4:
    image: gridswarm:latest
    command: ["agent", "default", "--dg", "DG4", "--run", "demo", "--endpoint", "tls/router:7447", "--mode", "realtime"]
    environment:
      GS_ZENOH_CONFIG: /deploy/clients/agent-DG4.json5
    volumes:
      - ./deploy/clients/agent-DG4.json5:/deploy/clients/agent-DG4.json5:ro
      - ./certs/ca.crt:/certs/ca.crt:ro
      - ./certs/agent-DG4.crt:/certs/agent-DG4.crt:ro
      - ./certs/agent-DG4.key:/certs/agent-DG4.key:ro
    depends_on: [router]

  agent-dg5:
    image: gridswarm:latest
    command: ["agent", "default", "--dg", "DG5", "--run", "demo", "--endpoint", "tls/router:7447", "--mode", "realtime"]
    environment:
      GS_ZENOH_CONFIG: /deploy/clients/agent-DG5.json5
    volumes:
      - ./deploy/clients/agent-DG5.json5:/deploy/clients/agent-DG5.json5:ro
      - ./certs/ca.crt:/certs/ca.crt:ro
      - ./certs/agent-DG5.crt:/certs/agent-DG5.crt:ro
      - ./certs/agent-DG5.key:/certs/agent-DG5.key:ro
    depends_on: [router]

  agent-dg6:
    image: gridswarm:latest
    command: ["agent", "default", "--dg", "DG6", "--run", "demo", "--endpoint", "tls/router:7447", "--mode", "realtime"]
    environment:
      GS_ZENOH_CONFIG: /deploy/clients/agent-DG6.json5
    volumes:
      - ./deploy/clients/agent-DG6.json5:/deploy/clients/agent-DG6.json5:ro
      - ./certs/ca.crt:/certs/ca.crt:ro
      - ./certs/agent-DG6.crt:/certs/agent-DG6.crt:ro
      - ./certs/agent-DG6.key:/certs/agent-DG6.key:ro
    depends_on: [router]

  agent-dg7:
    image: gridswarm:latest
    command: ["agent", "default", "--dg", "DG7", "--run", "demo", "--endpoint", "tls/router:7447", "--mode", "realtime"]
    environment:
      GS_ZENOH_CONFIG: /deploy/clients/agent-DG7.json5
    volumes:
      - ./deploy/clients/agent-DG7.json5:/deploy/clients/agent-DG7.json5:ro
      - ./certs/ca.crt:/certs/ca.crt:ro
      - ./certs/agent-DG7.crt:/certs/agent-DG7.crt:ro
      - ./certs/agent-DG7.key:/certs/agent-DG7.key:ro
    depends_on: [router]

  plant:
    image: gridswarm:latest
    command: ["plant", "default", "--run", "demo", "--endpoint", "tls/router:7447", "--mode", "realtime", "--scale", "1"]
    environment:
      GS_ZENOH_CONFIG: /deploy/clients/plant.json5
    volumes:
      - ./deploy/clients/plant.json5:/deploy/clients/plant.json5:ro
      - ./certs/ca.crt:/certs/ca.crt:ro
      - ./certs/plant.crt:/certs/plant.crt:ro
      - ./certs/plant.key:/certs/plant.key:ro
    depends_on: [router]
