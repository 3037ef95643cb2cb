# gridswarm image: every role of the swarm runs from it (see docker-compose.yml).
FROM python:3.11-slim
WORKDIR /opt/gridswarm
COPY pyproject.toml README.md ./
COPY gridswarm gridswarm
COPY plant plant
COPY agents agents
COPY dso dso
COPY bridge bridge
COPY scenarios scenarios
RUN pip install --no-cache-dir -e . && python -c "import gridswarm.plant.solvers.emt"
ENV NUMBA_CACHE_DIR=/tmp/numba OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1
ENTRYPOINT ["gridswarm"]
