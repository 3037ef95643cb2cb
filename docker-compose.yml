# gridswarm: scenario default, run 'demo', written by `gridswarm deploy` (do not edit: rerun it).
# Image: docker build --build-arg UID=$(id -u) --build-arg GID=$(id -g) -t gridswarm .
# Certificates: gridswarm deploy default --out . --cert-root /certs --certs --force (the CA: ca/)
# Run: docker compose up: it returns once the run is over (recording: runs/demo-<UTC time>/run.mcap);
# the router stays up for the next run (docker compose down ends it).
# The router's port 7447 is published on 127.0.0.1 only (GS_PUBLISH=0.0.0.0: on every interface).
# Links: docker compose run --rm operator links show --run demo --endpoint tls/router:7447
# More in docs/deployment.md.
services:
  router:
    image: gridswarm:latest
    attach: false
    command: ["router", "--run", "demo", "--endpoint", "tls/0.0.0.0:7447"]
    environment:
      GS_ZENOH_CONFIG: /deploy/router.json5
    volumes:
      - ./deploy/router.json5:/deploy/router.json5:ro
      - ./certs/ca.crt:/certs/ca.crt:ro
      - ./certs/router.crt:/certs/router.crt:ro
      - ./certs/router.key:/certs/router.key:ro
    ports: ["${GS_PUBLISH:-127.0.0.1}:7447:7447"]
    healthcheck:
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 7447), 1).close()"]
      interval: 1s
      retries: 120

  recorder:
    image: gridswarm:latest
    entrypoint: ["sh", "-c", "run=/runs/demo-$$(date -u +%Y%m%d-%H%M%S) && mkdir \"$$run\" && ln -sfn \"$$run\" /tmp/run && exec gridswarm \"$$@\"", "gridswarm"]
    command: ["record", "--run", "demo", "--endpoint", "tls/router:7447", "--out", "/tmp/run/run.mcap", "--scenario", "default", "--until-end"]
    environment:
      GS_ZENOH_CONFIG: /deploy/clients/recorder.json5
    volumes:
      - ./deploy/clients/recorder.json5:/deploy/clients/recorder.json5:ro
      - ./certs/ca.crt:/certs/ca.crt:ro
      - ./certs/recorder.crt:/certs/recorder.crt:ro
      - ./certs/recorder.key:/certs/recorder.key:ro
      - ./runs:/runs
    healthcheck:
      test: ["CMD", "test", "-f", "/tmp/run/run.mcap"]
      interval: 1s
      retries: 120
    depends_on:
      router: {condition: service_healthy}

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
    depends_on:
      router: {condition: service_healthy}
      recorder: {condition: service_healthy}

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
    depends_on:
      router: {condition: service_healthy}
      recorder: {condition: service_healthy}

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
    depends_on:
      router: {condition: service_healthy}
      recorder: {condition: service_healthy}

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
    depends_on:
      router: {condition: service_healthy}
      recorder: {condition: service_healthy}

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
    depends_on:
      router: {condition: service_healthy}
      recorder: {condition: service_healthy}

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
    depends_on:
      router: {condition: service_healthy}
      recorder: {condition: service_healthy}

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
    depends_on:
      router: {condition: service_healthy}
      recorder: {condition: service_healthy}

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
    depends_on:
      router: {condition: service_healthy}
      recorder: {condition: service_healthy}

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
    depends_on:
      router: {condition: service_healthy}
      recorder: {condition: service_healthy}

  operator:
    image: gridswarm:latest
    profiles: ["operator"]
    command: ["links", "show", "--run", "demo", "--endpoint", "tls/router:7447"]
    environment:
      GS_ZENOH_CONFIG: /deploy/clients/operator.json5
    volumes:
      - ./deploy/clients/operator.json5:/deploy/clients/operator.json5:ro
      - ./certs/ca.crt:/certs/ca.crt:ro
      - ./certs/operator.crt:/certs/operator.crt:ro
      - ./certs/operator.key:/certs/operator.key:ro
