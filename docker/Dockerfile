# syntax=docker/dockerfile:1
# tubeflight: the package (agent `offboard`, simulator `python -m sim`) with the MQTT extra.
# Build from the repository root:  docker build -f docker/Dockerfile -t tubeflight:local .
# (docker/compose.yaml does this for you: docker compose -f docker/compose.yaml up --build)

# --- stage 1: wheels. pycddlib-standalone has no binary wheel for every platform and is then
# compiled from its sdist (it bundles cddlib, no GMP needed), so this stage has a C compiler.
FROM python:3.11-slim AS wheels
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN apt-get update \
    && apt-get install -y --no-install-recommends build-essential \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY pyproject.toml README.md ./
COPY sets ./sets
COPY offboard ./offboard
COPY sim ./sim
RUN pip wheel --wheel-dir /wheels ".[mqtt]"

# --- stage 2: runtime, no compiler.
FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MAVLINK20=1 \
    MPLBACKEND=Agg
RUN --mount=type=bind,from=wheels,source=/wheels,target=/wheels \
    pip install --no-index --find-links /wheels "tubeflight[mqtt]" \
    && python -c "import offboard, sim, sets, aiomqtt, cdd" \
    && useradd --create-home --uid 1000 tubeflight \
    && mkdir -p /runs && chown tubeflight:tubeflight /runs

USER tubeflight
WORKDIR /runs
# 14540/udp: the agent's MAVLink offboard link (udpin); 14580/udp: the simulator's.
EXPOSE 14540/udp 14580/udp
CMD ["offboard", "--help"]
