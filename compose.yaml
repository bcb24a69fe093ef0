# Two services from one image: the surgery site (simulated phantom + manipulator) and the operation site
# (browser page), linked by a token both read from the environment:
#   export TELECATH_LINK_TOKEN=$(python3 -c 'import secrets; print(secrets.token_urlsafe(24))')
#   docker compose up --build      # then open http://127.0.0.1:8800/
# Inside the compose network the sites bind 0.0.0.0; only the operation page is published, on loopback.
# Broker mode (docs/scaling.md): `docker compose --profile broker up` adds the `nats` service (telecath broker:
# the bundled nats-server, generated users, credentials in the `broker` volume) and two operation sites joined to
# rig `rig1` through it, milan on 127.0.0.1:8801 and lyon on 127.0.0.1:8802; the surgery site then publishes the
# rig (service surgery-broker) and takes commands only from the lease holder.
services:
  nats:
    profiles: ["broker"]
    image: telecath:latest
    command: ["broker", "--host", "0.0.0.0", "--port", "4222", "--data", "/broker"]
    volumes:
      - broker:/broker
    expose:
      - "4222"
    healthcheck:
      test: ["CMD", "python", "-c", "import os; os.stat('/broker/credentials/operation.json')"]
      interval: 2s
      timeout: 3s
      retries: 20
    restart: unless-stopped
  surgery-broker:
    profiles: ["broker"]
    image: telecath:latest
    command: ["surgery-site", "--host", "0.0.0.0", "--port", "8700", "--source", "simple",
              "--broker", "nats://nats:4222", "--rig", "rig1", "--broker-credentials", "/broker/credentials/surgery.json"]
    environment:
      TELECATH_LINK_TOKEN: ${TELECATH_LINK_TOKEN:?set TELECATH_LINK_TOKEN to the same secret for both sites}
    volumes:
      - broker:/broker:ro
    depends_on:
      nats:
        condition: service_healthy
    restart: unless-stopped
  operation-milan:
    profiles: ["broker"]
    image: telecath:latest
    command: ["operation-site", "--host", "0.0.0.0", "--port", "8801", "--public-url", "http://127.0.0.1:8801",
              "--broker", "nats://nats:4222", "--rig", "rig1", "--site-name", "milan",
              "--broker-credentials", "/broker/credentials/operation.json", "--db", "/data/milan.sqlite"]
    environment:
      TELECATH_LINK_TOKEN: ${TELECATH_LINK_TOKEN:?set TELECATH_LINK_TOKEN to the same secret for both sites}
      TELECATH_INSTRUCTOR_KEY: ${TELECATH_INSTRUCTOR_KEY:-}
    volumes:
      - broker:/broker:ro
      - recordings:/data
    ports:
      - "127.0.0.1:8801:8801"
    depends_on:
      nats:
        condition: service_healthy
    restart: unless-stopped
  operation-lyon:
    profiles: ["broker"]
    image: telecath:latest
    command: ["operation-site", "--host", "0.0.0.0", "--port", "8802", "--public-url", "http://127.0.0.1:8802",
              "--broker", "nats://nats:4222", "--rig", "rig1", "--site-name", "lyon",
              "--broker-credentials", "/broker/credentials/operation.json", "--db", "/data/lyon.sqlite"]
    environment:
      TELECATH_LINK_TOKEN: ${TELECATH_LINK_TOKEN:?set TELECATH_LINK_TOKEN to the same secret for both sites}
      TELECATH_INSTRUCTOR_KEY: ${TELECATH_INSTRUCTOR_KEY:-}
    volumes:
      - broker:/broker:ro
      - recordings:/data
    ports:
      - "127.0.0.1:8802:8802"
    depends_on:
      nats:
        condition: service_healthy
    restart: unless-stopped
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
  broker: {}
