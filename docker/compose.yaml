# The service and the simulated mount as two containers, talking Modbus TCP on a private network.
#   XYMOUNT_TOKEN=$(python3 -c 'import secrets; print(secrets.token_urlsafe(24))') \
#     docker compose -f docker/compose.yaml up --build
# The API is then at http://127.0.0.1:8000/api/v1 (docs at /docs) on the host only.
name: xymount

services:
  simulator:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    command: ["simulator", "--modbus-tcp", "0.0.0.0:5020"]
    expose:
      - "5020"
    restart: unless-stopped

  service:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    command: ["serve", "--config", "/etc/xymount/config.json"]
    environment:
      XYMOUNT_TOKEN: ${XYMOUNT_TOKEN:?set XYMOUNT_TOKEN to a secret of at least 16 characters}
    volumes:
      - ./service-config.json:/etc/xymount/config.json:ro
      - xymount-data:/var/lib/xymount
    ports:
      - "127.0.0.1:8000:8000"
    ulimits:
      nice: 30  # lets the controller (not root here) take cycle.nice -10: docs/service.md, "Scheduling"
    depends_on:
      - simulator
    restart: unless-stopped

volumes:
  xymount-data:
