# gridswarm image: every process of the swarm runs from it, the router too (docker-compose.yml).
# The package is installed as a deployment installs it (a wheel into site-packages, not an editable
# checkout); the source is only there for the build and is removed after it. The processes run as
# the user gridswarm, whose uid and gid should be yours, so that it reads the keys `gridswarm
# deploy` wrote (0600) and writes ./runs:
#   docker build --build-arg UID=$(id -u) --build-arg GID=$(id -g) -t gridswarm .
FROM python:3.11-slim
ARG UID=1000
ARG GID=1000
# Set once, before the warm-up: the numba cache it fills is the one the processes read, and it must
# stay writable by the user that runs them (numba uses no cache folder it cannot write to).
ENV NUMBA_CACHE_DIR=/home/gridswarm/.cache/numba OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1
RUN groupadd --gid "$GID" gridswarm && useradd --uid "$UID" --gid "$GID" --create-home gridswarm \
    && mkdir /work /runs && chown gridswarm:gridswarm /work /runs
COPY pyproject.toml README.md LICENSE MANIFEST.in /src/gridswarm/
# gridswarm/plant, agents, dso, bridge and scenarios are links to the top-level folders: COPY keeps
# them as links, and the folders they point to come along
COPY gridswarm /src/gridswarm/gridswarm
COPY plant /src/gridswarm/plant
COPY agents /src/gridswarm/agents
COPY dso /src/gridswarm/dso
COPY bridge /src/gridswarm/bridge
COPY scenarios /src/gridswarm/scenarios
RUN pip install --no-cache-dir /src/gridswarm && rm -rf /src
USER gridswarm
WORKDIR /work
# Warm-up: compile every numba kernel into NUMBA_CACHE_DIR (the EMT solver's two and the reduced
# RK4's two, each .nbi + .nbc), so that a process starts in seconds rather than half a minute. The
# cache holds code for this machine's CPU: on another CPU model numba compiles once more.
RUN gridswarm simulate default --duration 0.01 --solver emt \
    && gridswarm simulate default --duration 0.01 --solver reduced --set gfr.level=ideal \
        --set gfr.lc_dynamic=false --set network.dynamic=false --set loads.dynamic=false \
    && test "$(find "$NUMBA_CACHE_DIR" -name '*.nbc' | wc -l)" -ge 4
ENTRYPOINT ["gridswarm"]
