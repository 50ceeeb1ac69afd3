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

# The dashboard (8000) and viser's 3D view (8080). Both listen on 0.0.0.0 inside the container
# so they can be published; compose publishes them on the host's loopback only, since viser has
# no authentication (the same reach as a server run on the host, where it binds 127.0.0.1).
EXPOSE 8000 8080
VOLUME ["/data"]
# Off loopback every read needs the token too (SOFTARM_TOKEN, or the one printed at start).
CMD ["softarm", "serve", "--host", "0.0.0.0", "--port", "8000", \
     "--viser-host", "0.0.0.0", "--viser-port", "8080", "--db", "/data/softarm.db"]
