# The softarm lab server. `docker compose up` runs it on the sim rig; see docker-compose.yml.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /srv/softarm

# Dependencies first (read from pyproject.toml), so editing the code does not reinstall them.
COPY pyproject.toml README.md ./
# The postgres extra (psycopg) lets the same image keep its records in PostgreSQL
# (docker compose --profile postgres).
RUN python -c "import tomllib; p = tomllib.load(open('pyproject.toml', 'rb'))['project']; \
print('\n'.join(p['dependencies'] + p['optional-dependencies']['postgres']))" \
    > /tmp/requirements.txt \
 && pip install -r /tmp/requirements.txt

COPY . .
# A plain (wheel) install: rigs/, migrations/ and static/ ship as package data.
RUN pip install --no-deps . \
 && useradd --system --create-home --groups dialout,video softarm \
 && mkdir -p /data && chown softarm /data
USER softarm

# viser (8080) listens on the container's loopback only (it has no authentication), so it is
# not reachable through a published port; the dashboard on 8000 is.
EXPOSE 8000
VOLUME ["/data"]
# 0.0.0.0 inside the container; compose publishes the ports on the host's loopback only.
# Off loopback every read needs the token too (SOFTARM_TOKEN, or the one printed at start).
CMD ["softarm", "serve", "--host", "0.0.0.0", "--port", "8000", \
     "--viser-port", "8080", "--db", "/data/softarm.db"]
