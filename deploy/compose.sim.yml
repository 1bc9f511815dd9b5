# Simulated hardware for docker-compose.yml: adds vehicle_sim and switches the back-ends to it.
#
#     docker compose -f docker-compose.yml -f deploy/compose.sim.yml up -d
#     docker compose -f docker-compose.yml -f deploy/compose.sim.yml --profile hermes up -d   # + a local Hermes
#
# - vehicle_sim runs the vehicle of SIM_SCENARIO named WHOAMI: NMEA on TCP port 5000, CAN frames on the bus;
# - gnss_proxy reads the simulator's NMEA (instead of the receiver), can_proxy and actuation use CAN over
#   python-can's udp_multicast (instead of SocketCAN);
# - every service moves from the host network to a private bridge network `lan`: udp_multicast cannot
#   pin an interface, and on a bridge the simulated CAN bus and OD4 stay inside the vehicle's containers.
# - comm_5g's Hermes is SIM_HERMES_URL, by default the local Hermes of profile `hermes`
#   (ws://hermes:8080/v1/vehicles, its monitor on http://127.0.0.1:${HERMES_PORT:-8080}/).  HERMES_URL of
#   .env is not used: it names the vehicle's Hermes as seen from the host network, and inside the bridge
#   127.0.0.1 is the container itself.  For a Hermes elsewhere, set SIM_HERMES_URL (the bridge reaches
#   other hosts through its gateway).
x-sim-can: &sim-can
  CIC_CAN_INTERFACE: udp_multicast
  CIC_CAN_CHANNEL: ${SIM_CAN_GROUP:-239.74.163.2}

services:
  vehicle_sim:
    image: ${CIC_IMAGE:-cic:latest}
    restart: unless-stopped
    init: true
    stop_grace_period: 10s
    networks: [lan]
    labels: {cic.vehicle: "${WHOAMI}", cic.service: vehicle_sim}
    volumes:
      - ${CIC_CONFIG_DIR:-./scenarios}:/etc/cic:ro
    command: >-
      vehicle-sim --scenario ${SIM_SCENARIO:-/etc/cic/astazero.yaml} --vehicle ${WHOAMI:?set WHOAMI in .env}
      --nmea-host 0.0.0.0 --nmea-tcp-port 5000 --start-delay ${SIM_START_DELAY:-5}
    environment:
      <<: *sim-can

  gnss_proxy:
    network_mode: !reset null
    networks: [lan]
    command: gnss-proxy --id 0 --nmea-tcp vehicle_sim:5000
    devices: !reset []

  can_proxy:
    network_mode: !reset null
    networks: [lan]
    environment:
      <<: *sim-can

  actuation:
    network_mode: !reset null
    networks: [lan]
    environment:
      <<: *sim-can

  controller:
    network_mode: !reset null
    networks: [lan]

  comm_5g:
    network_mode: !reset null
    networks: [lan]
    environment:
      CIC_HERMES: ${SIM_HERMES_URL:-ws://hermes:8080/v1/vehicles}

  hermes:
    profiles: [hermes]
    image: ${CIC_IMAGE:-cic:latest}
    restart: unless-stopped
    init: true
    networks: [lan]
    labels: {cic.service: hermes}
    volumes:
      - ${CIC_CONFIG_DIR:-./scenarios}:/etc/cic:ro
    command: hermes --host 0.0.0.0 --port 8080 --intersection ${INTERSECTION_FILE:?set INTERSECTION_FILE in .env}
    ports:
      - "127.0.0.1:${HERMES_PORT:-8080}:8080"

networks:
  lan:
    driver: bridge
