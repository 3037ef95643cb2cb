# gridswarm image: every role of the swarm runs from it (see docker-compose.yml). The package is
# installed as a deployment installs it (a wheel into site-packages, not an editable checkout); the
# source is only there for the build and is removed after it.
FROM python:3.11-slim
COPY pyproject.toml README.md LICENSE MANIFEST.in /src/gridswarm/
# gridswarm/plant, agents, dso, bridge and scenarios are links to the top-level folders: COPY keeps
# them as links, and the folders they point to come along
COPY gridswarm /src/gridswarm/gridswarm
COPY plant /src/gridswarm/plant
COPY agents /src/gridswarm/agents
COPY dso /src/gridswarm/dso
COPY bridge /src/gridswarm/bridge
COPY scenarios /src/gridswarm/scenarios
RUN pip install --no-cache-dir /src/gridswarm && rm -rf /src \
    && cd / && python -c "import gridswarm.scenario, gridswarm.plant.solvers.emt" && gridswarm --version
WORKDIR /work
ENV NUMBA_CACHE_DIR=/tmp/numba OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1
ENTRYPOINT ["gridswarm"]
