# `docker compose up`: the server on the simulated rig, the digital twin as a second service
# (`softarm twin`: plant, camera frames in shared memory, the board emulator on TCP), reached
# like hardware. After restarting the twin service, restart the server too (it maps the
# twin's shared memory at start).
# `docker compose --profile hardware up softarm-hardware`: the real arm (serial board + webcam);
# name the service so the sim one does not start too (both want the same ports).
# `docker compose --profile postgres up postgres softarm-pg`: the sim server with its trial
# records in a PostgreSQL service (one database for several rigs: point each rig's server at it
# with SOFTARM_DB_URL and its own --rig-name). Set SOFTARM_PG_PASSWORD to replace the default.
# The servers publish on the host's loopback only; open the URL the server prints (…/?token=…).
# Set SOFTARM_TOKEN in the environment (or an .env file) to keep the same token across restarts.

x-server: &server
  build: .
  image: softarm:latest
  restart: unless-stopped
  # The control loop asks for SCHED_FIFO (settings.rt_priority); a container needs this
  # capability for it (without it, or on a kernel with RT group scheduling, the log says it
  # was refused and the loop runs as an ordinary thread).
  cap_add: [SYS_NICE]
  environment:
    # Passed through only when set on the host; unset, the server generates and prints one.
    - SOFTARM_TOKEN
    # One rig per container: its loop real-time (off by default outside a container).
    - SOFTARM_RT_PRIORITY=50
  volumes:
    - softarm-data:/data
  ports:
    - "127.0.0.1:8000:8000"   # dashboard + REST + websocket
    # viser's 3D view (embedded in the dashboard). It has no authentication: the host's loopback
    # only, never 0.0.0.0. Inside the container it listens on 0.0.0.0 (--viser-host) to be
    # published at all.
    - "127.0.0.1:8080:8080"
  healthcheck:
    test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/api/health', timeout=2)"]
    interval: 10s
    timeout: 3s
    retries: 3
    start_period: 20s

services:
  # The sim rig's hardware: its frames in shared memory (the server shares this IPC namespace,
  # hence /dev/shm), its board on TCP (a pty cannot cross containers).
  twin:
    build: .
    image: softarm:latest
    restart: unless-stopped
    ipc: shareable
    cap_add: [SYS_NICE]  # --rt-priority: the twin stands in for hardware, with its own CPUs
    command: ["softarm", "twin", "--rig", "rigs/sim.toml", "--name", "softarm-twin",
              "--board-tcp", "0.0.0.0:7000", "--rt-priority", "49"]
    healthcheck:
      test: ["CMD", "python", "-c", "import os; os.stat('/dev/shm/softarm-twin-truth')"]
      interval: 5s
      timeout: 3s
      retries: 3
      start_period: 20s

  softarm:
    <<: *server
    ipc: "service:twin"
    environment:
      - SOFTARM_TOKEN
      - SOFTARM_RT_PRIORITY=50
      - 'SOFTARM_TWIN_ENDPOINTS={"board_port": "socket://twin:7000", "camera": "softarm-twin-camera", "truth": "softarm-twin-truth"}'
    depends_on:
      twin:
        condition: service_healthy
    command: ["softarm", "serve", "--rig", "rigs/sim.toml", "--host", "0.0.0.0",
              "--port", "8000", "--viser-host", "0.0.0.0", "--viser-port", "8080", "--db", "/data/softarm.db"]

  softarm-hardware:
    <<: *server
    profiles: ["hardware"]
    command: ["softarm", "serve", "--rig", "rigs/hardware.toml", "--host", "0.0.0.0",
              "--port", "8000", "--viser-host", "0.0.0.0", "--viser-port", "8080", "--db", "/data/softarm.db"]
    devices:
      - "/dev/ttyACM0:/dev/ttyACM0"   # the Arduino pressure board (rigs/hardware.toml [board].port)
      - "/dev/video0:/dev/video0"     # the webcam (rigs/hardware.toml [camera].source = "0")
    group_add:
      - dialout
      - video

  # Trial records in PostgreSQL; replays and other large files stay in the server's /data.
  softarm-pg:
    <<: *server
    profiles: ["postgres"]
    environment:
      - SOFTARM_TOKEN
      - SOFTARM_RT_PRIORITY=50
      - SOFTARM_DB_URL=postgresql+psycopg://softarm:${SOFTARM_PG_PASSWORD:-softarm}@postgres:5432/softarm
    command: ["softarm", "serve", "--rig", "rigs/sim.toml", "--host", "0.0.0.0",
              "--port", "8000", "--viser-host", "0.0.0.0", "--viser-port", "8080", "--data-dir", "/data"]
    depends_on:
      postgres:
        condition: service_healthy

  postgres:
    image: postgres:15
    profiles: ["postgres"]
    restart: unless-stopped
    environment:
      POSTGRES_USER: softarm
      POSTGRES_PASSWORD: ${SOFTARM_PG_PASSWORD:-softarm}
      POSTGRES_DB: softarm
    volumes:
      - softarm-pg:/var/lib/postgresql/data
    # Reached by the servers on compose's network; publish 127.0.0.1:5432 to add rigs elsewhere.
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U softarm -d softarm"]
      interval: 5s
      timeout: 3s
      retries: 10

volumes:
  softarm-data:
  softarm-pg:
