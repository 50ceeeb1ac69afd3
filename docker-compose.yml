# `docker compose up`: the server on the simulated rig (digital twin, simulated camera and board).
# `docker compose --profile hardware up softarm-hardware`: the real arm (serial board + webcam);
# name the service so the sim one does not start too (both want the same ports).
# Both publish on the host's loopback only; open the URL the server prints (…/?token=…).
# Set SOFTARM_TOKEN in the environment (or an .env file) to keep the same token across restarts.

x-server: &server
  build: .
  image: softarm:latest
  restart: unless-stopped
  environment:
    # Passed through only when set on the host; unset, the server generates and prints one.
    - SOFTARM_TOKEN
  volumes:
    - softarm-data:/data
  ports:
    - "127.0.0.1:8000:8000"   # dashboard + REST + websocket
    - "127.0.0.1:8080:8080"   # viser 3D view
  healthcheck:
    test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/api/health', timeout=2)"]
    interval: 10s
    timeout: 3s
    retries: 3
    start_period: 20s

services:
  softarm:
    <<: *server
    command: ["softarm", "serve", "--rig", "rigs/sim.toml", "--host", "0.0.0.0",
              "--port", "8000", "--viser-port", "8080", "--db", "/data/softarm.db"]

  softarm-hardware:
    <<: *server
    profiles: ["hardware"]
    command: ["softarm", "serve", "--rig", "rigs/hardware.toml", "--host", "0.0.0.0",
              "--port", "8000", "--viser-port", "8080", "--db", "/data/softarm.db"]
    devices:
      - "/dev/ttyACM0:/dev/ttyACM0"   # the Arduino pressure board (rigs/hardware.toml [board].port)
      - "/dev/video0:/dev/video0"     # the webcam (rigs/hardware.toml [camera].source = "0")
    group_add:
      - dialout
      - video

volumes:
  softarm-data:
