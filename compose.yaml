# Two services from one image: the surgery site (simulated phantom + manipulator) and the operation site
# (browser page), linked by a token both read from the environment:
#   export TELECATH_LINK_TOKEN=$(python3 -c 'import secrets; print(secrets.token_urlsafe(24))')
#   docker compose up --build      # then open http://127.0.0.1:8800/
# Inside the compose network the sites bind 0.0.0.0; only the operation page is published, on loopback.
services:
  surgery:
    build: .
    image: telecath:latest
    command: ["surgery-site", "--host", "0.0.0.0", "--port", "8700", "--source", "simple"]
    environment:
      TELECATH_LINK_TOKEN: ${TELECATH_LINK_TOKEN:?set TELECATH_LINK_TOKEN to the same secret for both sites}
      TELECATH_WATCHDOG_MS: ${TELECATH_WATCHDOG_MS:-500}
    expose:
      - "8700"
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8700/healthz')"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped
  operation:
    image: telecath:latest
    command: ["operation-site", "--surgery", "ws://surgery:8700", "--host", "0.0.0.0", "--port", "8800",
              "--db", "/data/telecath.sqlite", "--public-url", "http://127.0.0.1:8800"]
    environment:
      TELECATH_LINK_TOKEN: ${TELECATH_LINK_TOKEN:?set TELECATH_LINK_TOKEN to the same secret for both sites}
      # Creates sessions (telecath sessions create --site http://127.0.0.1:8800 --name ...); if unset, a random
      # key is printed once in this service's log.
      TELECATH_INSTRUCTOR_KEY: ${TELECATH_INSTRUCTOR_KEY:-}
    volumes:
      - recordings:/data
    ports:
      - "127.0.0.1:8800:8800"
    depends_on:
      surgery:
        condition: service_healthy
    restart: unless-stopped
volumes:
  recordings: {}
