# gridswarm on several hosts (or containers): one service per process, all clients of one Eclipse
# Zenoh router with TLS and access control (deploy/zenoh-router.json5). Build the image with
# `docker build -t gridswarm .`; put per-role certificates under certs/<role>/ (ca.crt,
# client.crt/key with the common names of deploy/zenoh-router.json5). The run name "demo" is the key
# prefix gs/demo/. Start order is handled by liveliness: the plant waits for the agents and the bridge.
services:
  router:
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/deploy/zenoh-router.json5"]
    volumes:
      - ./deploy:/deploy:ro
      - ./certs/router:/certs:ro
    ports: ["7447:7447"]

  recorder:
    command: ["record", "--run", "demo", "--endpoint", "tls/router:7447", "--out", "/runs/run.mcap"]
    image: gridswarm:latest
    environment:
      GS_ZENOH_CONFIG: /deploy/zenoh-client.json5
    volumes:
      - ./deploy:/deploy:ro
      - ./runs:/runs
      - ./certs/recorder:/certs:ro
    depends_on: [router]

  bridge:
    command: ["bridge", "default", "--run", "demo", "--endpoint", "tls/router:7447", "--mode", "realtime", "--seed", "0"]
    image: gridswarm:latest
    environment:
      GS_ZENOH_CONFIG: /deploy/zenoh-client.json5
    volumes:
      - ./deploy:/deploy:ro
      - ./certs/bridge:/certs:ro
    depends_on: [router]

  agent-dg1:
    command: ["agent", "default", "--dg", "DG1", "--run", "demo", "--endpoint", "tls/router:7447", "--mode", "realtime"]
    image: gridswarm:latest
    environment:
      GS_ZENOH_CONFIG: /deploy/zenoh-client.json5
    volumes:
      - ./deploy:/deploy:ro
      - ./certs/agent-DG1:/certs:ro
    depends_on: [router]

  agent-dg2:
    command: ["agent", "default", "--dg", "DG2", "--run", "demo", "--endpoint", "tls/router:7447", "--mode", "realtime"]
    image: gridswarm:latest
    environment:
      GS_ZENOH_CONFIG: /deploy/zenoh-client.json5
    volumes:
      - ./deploy:/deploy:ro
      - ./certs/agent-DG2:/certs:ro
    depends_on: [router]

  agent-dg3:
    command: ["agent", "default", "--dg", "DG3", "--run", "demo", "--endpoint", "tls/router:7447", "--mode", "realtime"]
    image: gridswarm:latest
    environment:
      GS_ZENOH_CONFIG: /deploy/zenoh-client.json5
    volumes:
      - ./deploy:/deploy:ro
      - ./certs/agent-DG3:/certs:ro
    depends_on: [router]

  agent-dg4:
    command: ["agent", "default", "--dg", "DG4", "--run", "demo", "--endpoint", "tls/router:7447", "--mode", "realtime"]
    image: gridswarm:latest
    environment:
      GS_ZENOH_CONFIG: /deploy/zenoh-client.json5
    volumes:
      - ./deploy:/deploy:ro
      - ./certs/agent-DG4:/certs:ro
    depends_on: [router]

  agent-dg5:
    command: ["agent", "default", "--dg", "DG5", "--run", "demo", "--endpoint", "tls/router:7447", "--mode", "realtime"]
    image: gridswarm:latest
    environment:
      GS_ZENOH_CONFIG: /deploy/zenoh-client.json5
    volumes:
      - ./deploy:/deploy:ro
      - ./certs/agent-DG5:/certs:ro
    depends_on: [router]

  agent-dg6:
    command: ["agent", "default", "--dg", "DG6", "--run", "demo", "--endpoint", "tls/router:7447", "--mode", "realtime"]
    image: gridswarm:latest
    environment:
      GS_ZENOH_CONFIG: /deploy/zenoh-client.json5
    volumes:
      - ./deploy:/deploy:ro
      - ./certs/agent-DG6:/certs:ro
    depends_on: [router]

  agent-dg7:
    command: ["agent", "default", "--dg", "DG7", "--run", "demo", "--endpoint", "tls/router:7447", "--mode", "realtime"]
    image: gridswarm:latest
    environment:
      GS_ZENOH_CONFIG: /deploy/zenoh-client.json5
    volumes:
      - ./deploy:/deploy:ro
      - ./certs/agent-DG7:/certs:ro
    depends_on: [router]

  plant:
    command: ["plant", "default", "--run", "demo", "--endpoint", "tls/router:7447", "--mode", "realtime", "--scale", "1"]
    image: gridswarm:latest
    environment:
      GS_ZENOH_CONFIG: /deploy/zenoh-client.json5
    volumes:
      - ./deploy:/deploy:ro
      - ./certs/plant:/certs:ro
    depends_on: [router]
