# A Zenoh network of simulators: a Zenoh router (Eclipse's image), two simulators
# (five C172s and one C172) that join it, and a browser view; optionally an autopilot.
# The network is locked: TLS and user/password, made once by docker/make_secrets.sh
# into docker/secrets (never committed), mounted read-only at /secrets.
#
#   docker/make_secrets.sh
#   docker-compose -f docker/compose.yaml up --build
#   # from the host (all 6 vehicles):
#   sitl remote --connect tls/localhost:7447 --zenoh-config docker/secrets/zenoh-host.json5 list
#   browser: http://127.0.0.1:7000                          # the view
#
# The autopilot (profile "autopilot", off unless asked for) is an image you name; it runs
# in the network namespace of its own simulator, "sim-ap", which serves ArduPilot's JSON
# backend on that namespace's loopback (UDP 9002) and joins the Zenoh network too:
#
#   AUTOPILOT_IMAGE=my/ardupilot-sitl:latest \
#   AUTOPILOT_COMMAND="arduplane --model JSON:127.0.0.1 --speedup 1 -I0" \
#   docker-compose -f docker/compose.yaml --profile autopilot up
#
# Everything published on the host binds 127.0.0.1 only.

x-sitl: &sitl
  build:
    context: ..
    dockerfile: docker/Dockerfile
  image: sitl:latest
  depends_on:
    - zenoh
  volumes:
    - ./secrets:/secrets:ro
  restart: unless-stopped

services:
  zenoh:
    image: ${ZENOH_IMAGE:-eclipse/zenoh:1.10.2}
    command: ["-c", "/secrets/zenoh.json5", "--listen", "tls/0.0.0.0:7447", "--no-multicast-scouting"]
    volumes:
      - ./secrets:/secrets:ro
    ports:
      - "127.0.0.1:7447:7447"
    restart: unless-stopped

  sim1:
    <<: *sitl
    command:
      - run
      - --scenario
      - c172_five
      - --start
      - air
      - --sim-name
      - sim1
      - --no-mavlink
      - --no-view
      - --zenoh-listen
      - "off"
      - --zenoh-config
      - /secrets/zenoh.json5
      - --zenoh-connect
      - tls/zenoh:7447

  sim2:
    <<: *sitl
    command:
      - run
      - --start
      - air
      - --sim-name
      - sim2
      - --no-mavlink
      - --no-view
      - --zenoh-listen
      - "off"
      - --zenoh-config
      - /secrets/zenoh.json5
      - --zenoh-connect
      - tls/zenoh:7447

  # The browser view of a simulator on the same network: its own C172 and, from Zenoh,
  # the other simulators' vehicles.
  view:
    <<: *sitl
    command:
      - run
      - --start
      - air
      - --sim-name
      - view
      - --no-mavlink
      - --view-host
      - 0.0.0.0
      - --view-port
      - "7000"
      - --zenoh-listen
      - "off"
      - --zenoh-config
      - /secrets/zenoh.json5
      - --zenoh-connect
      - tls/zenoh:7447
    ports:
      - "127.0.0.1:7000:7000"

  sim-ap:
    <<: *sitl
    profiles: ["autopilot"]
    command:
      - run
      - --start
      - runway
      - --sim-name
      - sim-ap
      - --ardupilot
      - --no-view
      - --zenoh-listen
      - "off"
      - --zenoh-config
      - /secrets/zenoh.json5
      - --zenoh-connect
      - tls/zenoh:7447

  autopilot:
    image: ${AUTOPILOT_IMAGE:-set-AUTOPILOT_IMAGE-to-your-autopilot-image}
    profiles: ["autopilot"]
    command: ${AUTOPILOT_COMMAND:-}
    network_mode: "service:sim-ap"
    depends_on:
      - sim-ap
    restart: unless-stopped
