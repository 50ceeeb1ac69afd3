# The softarm lab server. `docker compose up` runs it on the sim rig; see docker-compose.yml.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /srv/softarm

# Dependencies first, so editing the code does not reinstall them.
COPY pyproject.toml README.md ./
COPY app/__init__.py app/__init__.py
COPY core/__init__.py core/__init__.py
# The postgres extra (psycopg) lets the same image keep its records in PostgreSQL
# (docker compose --profile postgres).
RUN pip install ".[postgres]"

COPY . .
# Editable: rigs/, migrations/ and static/ are found next to the packages, not in site-packages.
RUN pip install --no-deps -e . \
 && useradd --system --create-home --groups dialout,video softarm \
 && mkdir -p /data && chown softarm /data
USER softarm

EXPOSE 8000 8080
VOLUME ["/data"]
# 0.0.0.0 inside the container; compose publishes the ports on the host's loopback only.
# Off loopback every read needs the token too (SOFTARM_TOKEN, or the one printed at start).
CMD ["softarm", "serve", "--rig", "rigs/sim.toml", "--host", "0.0.0.0", "--port", "8000", \
     "--viser-port", "8080", "--db", "/data/softarm.db"]
