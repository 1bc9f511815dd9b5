# The fleet of scenario astazero-paper over 3 Hermes sites and NATS (e1: FH16; e2: XC90; e3: S90).
# Generated from the scenario file by `cic fleet compose scenarios/astazero.yaml --sites 3`: do not edit, regenerate.
#
#     cic fleet up scenarios/astazero.yaml --sites 3        # or: docker compose -f deploy/fleet-sites.yml up -d
#     cic fleet down scenarios/astazero.yaml --sites 3
#
# Each site's monitor: http://127.0.0.1:PORT/ with the site's PORT: e1 ${CIC_HERMES_PORT_E1:-8080}, e2
# ${CIC_HERMES_PORT_E2:-8081}, e3 ${CIC_HERMES_PORT_E3:-8082}.
# Recordings and the Hermes logs: the folder CIC_FLEET_OUT (cic fleet up: out/fleet), else the volume
# cic-fleet-data.
# Each vehicle's services are on its own bridge network (its LAN); each site's Hermes and the comm_5g containers
# of its vehicles share the site's internal network g5_<site>; the nats-server and every Hermes share the internal
# network backhaul.  Settings (environment): CIC_IMAGE, CIC_NATS_IMAGE, CIC_HERMES_PORT_<SITE>, CIC_FLEET_OUT,
# CIC_SCENARIO_DIR, CIC_FLEET_START_FILE, CIC_SIM_START_DELAY, CIC_TIME_WARP (tools/containers/fleet.py).
name: cic-fleet
services:
  nats:
    image: ${CIC_NATS_IMAGE:-cic-nats:latest}
    command: [--jetstream, --store_dir, /var/lib/nats, --http_port, '8222', --server_name, nats]
    restart: unless-stopped
    stop_grace_period: 10s
    labels:
      cic.service: nats
    networks:
      backhaul: {}
    logging:
      driver: json-file
      options:
        max-size: 10m
        max-file: '3'
  hermes-e1:
    image: ${CIC_IMAGE:-cic:latest}
    entrypoint: [python, -m, tools.demo.timewarp]
    command: [hermes, --host, 0.0.0.0, --port, '8080', --intersection, /etc/cic/scenario/astazero-intersection.yaml,
      --log, /var/lib/cic/hermes-e1.log, --nats, 'nats://nats:4222', --site, e1]
    init: true
    restart: unless-stopped
    stop_grace_period: 10s
    labels:
      cic.service: hermes
      cic.site: e1
    environment:
      CIC_TIME_WARP: ${CIC_TIME_WARP:-}
    volumes: ['${CIC_SCENARIO_DIR:-../scenarios}:/etc/cic/scenario:ro', '${CIC_FLEET_OUT:-cic-fleet-data}:/var/lib/cic']
    networks:
      g5_e1:
        aliases: [hermes]
      edge_e1: {}
      backhaul: {}
    healthcheck:
      test: [CMD-SHELL, 'f="$${CIC_HEALTH_FILE:-/tmp/cic-health.json}"; test $$(( $$(date +%s) - $$(stat -c %Y "$$f")
          )) -le 5 && grep -q ''"ok": true'' "$$f"']
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 30s
    logging:
      driver: json-file
      options:
        max-size: 10m
        max-file: '3'
    ports: ['127.0.0.1:${CIC_HERMES_PORT_E1:-8080}:8080']
    depends_on:
      nats:
        condition: service_healthy
  hermes-e2:
    image: ${CIC_IMAGE:-cic:latest}
    entrypoint: [python, -m, tools.demo.timewarp]
    command: [hermes, --host, 0.0.0.0, --port, '8080', --intersection, /etc/cic/scenario/astazero-intersection.yaml,
      --log, /var/lib/cic/hermes-e2.log, --nats, 'nats://nats:4222', --site, e2]
    init: true
    restart: unless-stopped
    stop_grace_period: 10s
    labels:
      cic.service: hermes
      cic.site: e2
    environment:
      CIC_TIME_WARP: ${CIC_TIME_WARP:-}
    volumes: ['${CIC_SCENARIO_DIR:-../scenarios}:/etc/cic/scenario:ro', '${CIC_FLEET_OUT:-cic-fleet-data}:/var/lib/cic']
    networks:
      g5_e2:
        aliases: [hermes]
      edge_e2: {}
      backhaul: {}
    healthcheck:
      test: [CMD-SHELL, 'f="$${CIC_HEALTH_FILE:-/tmp/cic-health.json}"; test $$(( $$(date +%s) - $$(stat -c %Y "$$f")
          )) -le 5 && grep -q ''"ok": true'' "$$f"']
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 30s
    logging:
      driver: json-file
      options:
        max-size: 10m
        max-file: '3'
    ports: ['127.0.0.1:${CIC_HERMES_PORT_E2:-8081}:8080']
    depends_on:
      nats:
        condition: service_healthy
  hermes-e3:
    image: ${CIC_IMAGE:-cic:latest}
    entrypoint: [python, -m, tools.demo.timewarp]
    command: [hermes, --host, 0.0.0.0, --port, '8080', --intersection, /etc/cic/scenario/astazero-intersection.yaml,
      --log, /var/lib/cic/hermes-e3.log, --nats, 'nats://nats:4222', --site, e3]
    init: true
    restart: unless-stopped
    stop_grace_period: 10s
    labels:
      cic.service: hermes
      cic.site: e3
    environment:
      CIC_TIME_WARP: ${CIC_TIME_WARP:-}
    volumes: ['${CIC_SCENARIO_DIR:-../scenarios}:/etc/cic/scenario:ro', '${CIC_FLEET_OUT:-cic-fleet-data}:/var/lib/cic']
    networks:
      g5_e3:
        aliases: [hermes]
      edge_e3: {}
      backhaul: {}
    healthcheck:
      test: [CMD-SHELL, 'f="$${CIC_HEALTH_FILE:-/tmp/cic-health.json}"; test $$(( $$(date +%s) - $$(stat -c %Y "$$f")
          )) -le 5 && grep -q ''"ok": true'' "$$f"']
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 30s
    logging:
      driver: json-file
      options:
        max-size: 10m
        max-file: '3'
    ports: ['127.0.0.1:${CIC_HERMES_PORT_E3:-8082}:8080']
    depends_on:
      nats:
        condition: service_healthy
  fh16-vehicle_sim:
    image: ${CIC_IMAGE:-cic:latest}
    entrypoint: [python, -m, tools.demo.timewarp]
    command: [vehicle-sim, --scenario, /etc/cic/scenario/astazero.yaml, --vehicle, FH16, --intersection, /etc/cic/scenario/astazero-intersection.yaml,
      --nmea-host, 0.0.0.0, --nmea-tcp-port, '5000', --can-interface, udp_multicast, --can-channel, 239.74.163.2,
      --start-delay, '${CIC_SIM_START_DELAY:-6}']
    init: true
    restart: unless-stopped
    stop_grace_period: 10s
    labels:
      cic.vehicle: FH16
      cic.service: vehicle_sim
      cic.site: e1
    environment:
      CIC_TIME_WARP: ${CIC_TIME_WARP:-}
      CIC_START_FILE: ${CIC_FLEET_START_FILE:-}
      CIC_PREIMPORT: services.common.scenario,services.common.geometry,services.common.canbus.loopback,cantools,yaml
    volumes: ['${CIC_SCENARIO_DIR:-../scenarios}:/etc/cic/scenario:ro', '${CIC_FLEET_OUT:-cic-fleet-data}:/var/lib/cic']
    networks:
      lan_fh16:
        aliases: [vehicle-sim]
    healthcheck:
      test: [CMD-SHELL, 'f="$${CIC_HEALTH_FILE:-/tmp/cic-health.json}"; test $$(( $$(date +%s) - $$(stat -c %Y "$$f")
          )) -le 5 && grep -q ''"ok": true'' "$$f"']
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 30s
    logging:
      driver: json-file
      options:
        max-size: 10m
        max-file: '3'
  fh16-gnss_proxy:
    image: ${CIC_IMAGE:-cic:latest}
    entrypoint: [python, -m, tools.demo.timewarp]
    command: [gnss-proxy, --cid, '221', --id, '0', --nmea-tcp, 'vehicle-sim:5000']
    init: true
    restart: unless-stopped
    stop_grace_period: 10s
    labels:
      cic.vehicle: FH16
      cic.service: gnss_proxy
      cic.site: e1
    environment:
      CIC_TIME_WARP: ${CIC_TIME_WARP:-}
    volumes: ['${CIC_SCENARIO_DIR:-../scenarios}:/etc/cic/scenario:ro']
    networks: &id001
      lan_fh16: {}
    healthcheck:
      test: [CMD-SHELL, 'f="$${CIC_HEALTH_FILE:-/tmp/cic-health.json}"; test $$(( $$(date +%s) - $$(stat -c %Y "$$f")
          )) -le 5 && grep -q ''"ok": true'' "$$f"']
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 30s
    logging:
      driver: json-file
      options:
        max-size: 10m
        max-file: '3'
  fh16-can_proxy:
    image: ${CIC_IMAGE:-cic:latest}
    entrypoint: [python, -m, tools.demo.timewarp]
    command: [can-proxy, --cid, '221', --id, '1', --can-interface, udp_multicast, --can-channel, 239.74.163.2]
    init: true
    restart: unless-stopped
    stop_grace_period: 10s
    labels:
      cic.vehicle: FH16
      cic.service: can_proxy
      cic.site: e1
    environment:
      CIC_TIME_WARP: ${CIC_TIME_WARP:-}
    volumes: ['${CIC_SCENARIO_DIR:-../scenarios}:/etc/cic/scenario:ro']
    networks: *id001
    healthcheck:
      test: [CMD-SHELL, 'f="$${CIC_HEALTH_FILE:-/tmp/cic-health.json}"; test $$(( $$(date +%s) - $$(stat -c %Y "$$f")
          )) -le 5 && grep -q ''"ok": true'' "$$f"']
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 30s
    logging:
      driver: json-file
      options:
        max-size: 10m
        max-file: '3'
  fh16-actuation:
    image: ${CIC_IMAGE:-cic:latest}
    entrypoint: [python, -m, tools.demo.timewarp]
    command: [actuation, --cid, '221', --id, '2', --can-interface, udp_multicast, --can-channel, 239.74.163.2, --request-sender,
      '3', --dry-run]
    init: true
    restart: unless-stopped
    stop_grace_period: 10s
    labels:
      cic.vehicle: FH16
      cic.service: actuation
      cic.site: e1
    environment:
      CIC_TIME_WARP: ${CIC_TIME_WARP:-}
    volumes: ['${CIC_SCENARIO_DIR:-../scenarios}:/etc/cic/scenario:ro']
    networks: *id001
    healthcheck:
      test: [CMD-SHELL, 'f="$${CIC_HEALTH_FILE:-/tmp/cic-health.json}"; test $$(( $$(date +%s) - $$(stat -c %Y "$$f")
          )) -le 5 && grep -q ''"ok": true'' "$$f"']
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 30s
    logging:
      driver: json-file
      options:
        max-size: 10m
        max-file: '3'
  fh16-controller:
    image: ${CIC_IMAGE:-cic:latest}
    entrypoint: [python, -m, tools.demo.timewarp]
    command: [controller, --cid, '221', --id, '3', --scenario, /etc/cic/scenario/astazero.yaml, --intersection,
      /etc/cic/scenario/astazero-intersection.yaml, --whoami, FH16, --gnss-id, '0', --can-id, '1', --predict, --eps-p,
      '1', --eps-v, '0.5', --jerk-max, '10']
    init: true
    restart: unless-stopped
    stop_grace_period: 10s
    labels:
      cic.vehicle: FH16
      cic.service: controller
      cic.site: e1
    environment:
      CIC_TIME_WARP: ${CIC_TIME_WARP:-}
    volumes: ['${CIC_SCENARIO_DIR:-../scenarios}:/etc/cic/scenario:ro']
    networks: *id001
    healthcheck:
      test: [CMD-SHELL, 'f="$${CIC_HEALTH_FILE:-/tmp/cic-health.json}"; test $$(( $$(date +%s) - $$(stat -c %Y "$$f")
          )) -le 5 && grep -q ''"ok": true'' "$$f"']
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 30s
    logging:
      driver: json-file
      options:
        max-size: 10m
        max-file: '3'
  fh16-comm_5g:
    image: ${CIC_IMAGE:-cic:latest}
    entrypoint: [python, -m, tools.demo.timewarp]
    command: [comm-5g, --cid, '221', --id, '4', --hermes, 'ws://hermes:8080/v1/vehicles', --whoami, FH16, --vehicle-type,
      truck, --automation, human, --length, '7.8', --intersection, /etc/cic/scenario/astazero-intersection.yaml,
      --path, south_north, --gnss-id, '0', --controller-id, '3']
    init: true
    restart: unless-stopped
    stop_grace_period: 10s
    labels:
      cic.vehicle: FH16
      cic.service: comm_5g
      cic.site: e1
    environment:
      CIC_TIME_WARP: ${CIC_TIME_WARP:-}
    volumes: ['${CIC_SCENARIO_DIR:-../scenarios}:/etc/cic/scenario:ro']
    networks:
      lan_fh16: {}
      g5_e1: {}
    healthcheck:
      test: [CMD-SHELL, 'f="$${CIC_HEALTH_FILE:-/tmp/cic-health.json}"; test $$(( $$(date +%s) - $$(stat -c %Y "$$f")
          )) -le 5 && grep -q ''"ok": true'' "$$f"']
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 30s
    logging:
      driver: json-file
      options:
        max-size: 10m
        max-file: '3'
    depends_on: [hermes-e1]
  fh16-recorder:
    image: ${CIC_IMAGE:-cic:latest}
    entrypoint: [python, -m, tools.demo.timewarp]
    command: [od4, record, --cid, '221', -o, /var/lib/cic/FH16.rec]
    init: true
    restart: unless-stopped
    stop_grace_period: 10s
    labels:
      cic.vehicle: FH16
      cic.service: recorder
      cic.site: e1
    environment:
      CIC_TIME_WARP: ${CIC_TIME_WARP:-}
    volumes: ['${CIC_SCENARIO_DIR:-../scenarios}:/etc/cic/scenario:ro', '${CIC_FLEET_OUT:-cic-fleet-data}:/var/lib/cic']
    networks: *id001
    healthcheck:
      test: [CMD-SHELL, test $$(( $$(date +%s) - $$(stat -c %Y /var/lib/cic/FH16.rec) )) -le 15]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 90s
    logging:
      driver: json-file
      options:
        max-size: 10m
        max-file: '3'
  xc90-vehicle_sim:
    image: ${CIC_IMAGE:-cic:latest}
    entrypoint: [python, -m, tools.demo.timewarp]
    command: [vehicle-sim, --scenario, /etc/cic/scenario/astazero.yaml, --vehicle, XC90, --intersection, /etc/cic/scenario/astazero-intersection.yaml,
      --nmea-host, 0.0.0.0, --nmea-tcp-port, '5000', --can-interface, udp_multicast, --can-channel, 239.74.163.2,
      --start-delay, '${CIC_SIM_START_DELAY:-6}']
    init: true
    restart: unless-stopped
    stop_grace_period: 10s
    labels:
      cic.vehicle: XC90
      cic.service: vehicle_sim
      cic.site: e2
    environment:
      CIC_TIME_WARP: ${CIC_TIME_WARP:-}
      CIC_START_FILE: ${CIC_FLEET_START_FILE:-}
      CIC_PREIMPORT: services.common.scenario,services.common.geometry,services.common.canbus.loopback,cantools,yaml
    volumes: ['${CIC_SCENARIO_DIR:-../scenarios}:/etc/cic/scenario:ro', '${CIC_FLEET_OUT:-cic-fleet-data}:/var/lib/cic']
    networks:
      lan_xc90:
        aliases: [vehicle-sim]
    healthcheck:
      test: [CMD-SHELL, 'f="$${CIC_HEALTH_FILE:-/tmp/cic-health.json}"; test $$(( $$(date +%s) - $$(stat -c %Y "$$f")
          )) -le 5 && grep -q ''"ok": true'' "$$f"']
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 30s
    logging:
      driver: json-file
      options:
        max-size: 10m
        max-file: '3'
  xc90-gnss_proxy:
    image: ${CIC_IMAGE:-cic:latest}
    entrypoint: [python, -m, tools.demo.timewarp]
    command: [gnss-proxy, --cid, '222', --id, '0', --nmea-tcp, 'vehicle-sim:5000']
    init: true
    restart: unless-stopped
    stop_grace_period: 10s
    labels:
      cic.vehicle: XC90
      cic.service: gnss_proxy
      cic.site: e2
    environment:
      CIC_TIME_WARP: ${CIC_TIME_WARP:-}
    volumes: ['${CIC_SCENARIO_DIR:-../scenarios}:/etc/cic/scenario:ro']
    networks: &id002
      lan_xc90: {}
    healthcheck:
      test: [CMD-SHELL, 'f="$${CIC_HEALTH_FILE:-/tmp/cic-health.json}"; test $$(( $$(date +%s) - $$(stat -c %Y "$$f")
          )) -le 5 && grep -q ''"ok": true'' "$$f"']
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 30s
    logging:
      driver: json-file
      options:
        max-size: 10m
        max-file: '3'
  xc90-can_proxy:
    image: ${CIC_IMAGE:-cic:latest}
    entrypoint: [python, -m, tools.demo.timewarp]
    command: [can-proxy, --cid, '222', --id, '1', --can-interface, udp_multicast, --can-channel, 239.74.163.2]
    init: true
    restart: unless-stopped
    stop_grace_period: 10s
    labels:
      cic.vehicle: XC90
      cic.service: can_proxy
      cic.site: e2
    environment:
      CIC_TIME_WARP: ${CIC_TIME_WARP:-}
    volumes: ['${CIC_SCENARIO_DIR:-../scenarios}:/etc/cic/scenario:ro']
    networks: *id002
    healthcheck:
      test: [CMD-SHELL, 'f="$${CIC_HEALTH_FILE:-/tmp/cic-health.json}"; test $$(( $$(date +%s) - $$(stat -c %Y "$$f")
          )) -le 5 && grep -q ''"ok": true'' "$$f"']
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 30s
    logging:
      driver: json-file
      options:
        max-size: 10m
        max-file: '3'
  xc90-actuation:
    image: ${CIC_IMAGE:-cic:latest}
    entrypoint: [python, -m, tools.demo.timewarp]
    command: [actuation, --cid, '222', --id, '2', --can-interface, udp_multicast, --can-channel, 239.74.163.2, --request-sender,
      '3']
    init: true
    restart: unless-stopped
    stop_grace_period: 10s
    labels:
      cic.vehicle: XC90
      cic.service: actuation
      cic.site: e2
    environment:
      CIC_TIME_WARP: ${CIC_TIME_WARP:-}
    volumes: ['${CIC_SCENARIO_DIR:-../scenarios}:/etc/cic/scenario:ro']
    networks: *id002
    healthcheck:
      test: [CMD-SHELL, 'f="$${CIC_HEALTH_FILE:-/tmp/cic-health.json}"; test $$(( $$(date +%s) - $$(stat -c %Y "$$f")
          )) -le 5 && grep -q ''"ok": true'' "$$f"']
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 30s
    logging:
      driver: json-file
      options:
        max-size: 10m
        max-file: '3'
  xc90-controller:
    image: ${CIC_IMAGE:-cic:latest}
    entrypoint: [python, -m, tools.demo.timewarp]
    command: [controller, --cid, '222', --id, '3', --scenario, /etc/cic/scenario/astazero.yaml, --intersection,
      /etc/cic/scenario/astazero-intersection.yaml, --whoami, XC90, --gnss-id, '0', --can-id, '1', --predict, --eps-p,
      '1', --eps-v, '0.5', --jerk-max, '10']
    init: true
    restart: unless-stopped
    stop_grace_period: 10s
    labels:
      cic.vehicle: XC90
      cic.service: controller
      cic.site: e2
    environment:
      CIC_TIME_WARP: ${CIC_TIME_WARP:-}
    volumes: ['${CIC_SCENARIO_DIR:-../scenarios}:/etc/cic/scenario:ro']
    networks: *id002
    healthcheck:
      test: [CMD-SHELL, 'f="$${CIC_HEALTH_FILE:-/tmp/cic-health.json}"; test $$(( $$(date +%s) - $$(stat -c %Y "$$f")
          )) -le 5 && grep -q ''"ok": true'' "$$f"']
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 30s
    logging:
      driver: json-file
      options:
        max-size: 10m
        max-file: '3'
  xc90-comm_5g:
    image: ${CIC_IMAGE:-cic:latest}
    entrypoint: [python, -m, tools.demo.timewarp]
    command: [comm-5g, --cid, '222', --id, '4', --hermes, 'ws://hermes:8080/v1/vehicles', --whoami, XC90, --vehicle-type,
      car, --automation, autonomous, --length, '4.6', --intersection, /etc/cic/scenario/astazero-intersection.yaml,
      --path, west_east, --gnss-id, '0', --controller-id, '3']
    init: true
    restart: unless-stopped
    stop_grace_period: 10s
    labels:
      cic.vehicle: XC90
      cic.service: comm_5g
      cic.site: e2
    environment:
      CIC_TIME_WARP: ${CIC_TIME_WARP:-}
    volumes: ['${CIC_SCENARIO_DIR:-../scenarios}:/etc/cic/scenario:ro']
    networks:
      lan_xc90: {}
      g5_e2: {}
    healthcheck:
      test: [CMD-SHELL, 'f="$${CIC_HEALTH_FILE:-/tmp/cic-health.json}"; test $$(( $$(date +%s) - $$(stat -c %Y "$$f")
          )) -le 5 && grep -q ''"ok": true'' "$$f"']
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 30s
    logging:
      driver: json-file
      options:
        max-size: 10m
        max-file: '3'
    depends_on: [hermes-e2]
  xc90-recorder:
    image: ${CIC_IMAGE:-cic:latest}
    entrypoint: [python, -m, tools.demo.timewarp]
    command: [od4, record, --cid, '222', -o, /var/lib/cic/XC90.rec]
    init: true
    restart: unless-stopped
    stop_grace_period: 10s
    labels:
      cic.vehicle: XC90
      cic.service: recorder
      cic.site: e2
    environment:
      CIC_TIME_WARP: ${CIC_TIME_WARP:-}
    volumes: ['${CIC_SCENARIO_DIR:-../scenarios}:/etc/cic/scenario:ro', '${CIC_FLEET_OUT:-cic-fleet-data}:/var/lib/cic']
    networks: *id002
    healthcheck:
      test: [CMD-SHELL, test $$(( $$(date +%s) - $$(stat -c %Y /var/lib/cic/XC90.rec) )) -le 15]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 90s
    logging:
      driver: json-file
      options:
        max-size: 10m
        max-file: '3'
  s90-vehicle_sim:
    image: ${CIC_IMAGE:-cic:latest}
    entrypoint: [python, -m, tools.demo.timewarp]
    command: [vehicle-sim, --scenario, /etc/cic/scenario/astazero.yaml, --vehicle, S90, --intersection, /etc/cic/scenario/astazero-intersection.yaml,
      --nmea-host, 0.0.0.0, --nmea-tcp-port, '5000', --can-interface, udp_multicast, --can-channel, 239.74.163.2,
      --start-delay, '${CIC_SIM_START_DELAY:-6}']
    init: true
    restart: unless-stopped
    stop_grace_period: 10s
    labels:
      cic.vehicle: S90
      cic.service: vehicle_sim
      cic.site: e3
    environment:
      CIC_TIME_WARP: ${CIC_TIME_WARP:-}
      CIC_START_FILE: ${CIC_FLEET_START_FILE:-}
      CIC_PREIMPORT: services.common.scenario,services.common.geometry,services.common.canbus.loopback,cantools,yaml
    volumes: ['${CIC_SCENARIO_DIR:-../scenarios}:/etc/cic/scenario:ro', '${CIC_FLEET_OUT:-cic-fleet-data}:/var/lib/cic']
    networks:
      lan_s90:
        aliases: [vehicle-sim]
    healthcheck:
      test: [CMD-SHELL, 'f="$${CIC_HEALTH_FILE:-/tmp/cic-health.json}"; test $$(( $$(date +%s) - $$(stat -c %Y "$$f")
          )) -le 5 && grep -q ''"ok": true'' "$$f"']
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 30s
    logging:
      driver: json-file
      options:
        max-size: 10m
        max-file: '3'
  s90-gnss_proxy:
    image: ${CIC_IMAGE:-cic:latest}
    entrypoint: [python, -m, tools.demo.timewarp]
    command: [gnss-proxy, --cid, '223', --id, '0', --nmea-tcp, 'vehicle-sim:5000']
    init: true
    restart: unless-stopped
    stop_grace_period: 10s
    labels:
      cic.vehicle: S90
      cic.service: gnss_proxy
      cic.site: e3
    environment:
      CIC_TIME_WARP: ${CIC_TIME_WARP:-}
    volumes: ['${CIC_SCENARIO_DIR:-../scenarios}:/etc/cic/scenario:ro']
    networks: &id003
      lan_s90: {}
    healthcheck:
      test: [CMD-SHELL, 'f="$${CIC_HEALTH_FILE:-/tmp/cic-health.json}"; test $$(( $$(date +%s) - $$(stat -c %Y "$$f")
          )) -le 5 && grep -q ''"ok": true'' "$$f"']
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 30s
    logging:
      driver: json-file
      options:
        max-size: 10m
        max-file: '3'
  s90-can_proxy:
    image: ${CIC_IMAGE:-cic:latest}
    entrypoint: [python, -m, tools.demo.timewarp]
    command: [can-proxy, --cid, '223', --id, '1', --can-interface, udp_multicast, --can-channel, 239.74.163.2]
    init: true
    restart: unless-stopped
    stop_grace_period: 10s
    labels:
      cic.vehicle: S90
      cic.service: can_proxy
      cic.site: e3
    environment:
      CIC_TIME_WARP: ${CIC_TIME_WARP:-}
    volumes: ['${CIC_SCENARIO_DIR:-../scenarios}:/etc/cic/scenario:ro']
    networks: *id003
    healthcheck:
      test: [CMD-SHELL, 'f="$${CIC_HEALTH_FILE:-/tmp/cic-health.json}"; test $$(( $$(date +%s) - $$(stat -c %Y "$$f")
          )) -le 5 && grep -q ''"ok": true'' "$$f"']
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 30s
    logging:
      driver: json-file
      options:
        max-size: 10m
        max-file: '3'
  s90-actuation:
    image: ${CIC_IMAGE:-cic:latest}
    entrypoint: [python, -m, tools.demo.timewarp]
    command: [actuation, --cid, '223', --id, '2', --can-interface, udp_multicast, --can-channel, 239.74.163.2, --request-sender,
      '3']
    init: true
    restart: unless-stopped
    stop_grace_period: 10s
    labels:
      cic.vehicle: S90
      cic.service: actuation
      cic.site: e3
    environment:
      CIC_TIME_WARP: ${CIC_TIME_WARP:-}
    volumes: ['${CIC_SCENARIO_DIR:-../scenarios}:/etc/cic/scenario:ro']
    networks: *id003
    healthcheck:
      test: [CMD-SHELL, 'f="$${CIC_HEALTH_FILE:-/tmp/cic-health.json}"; test $$(( $$(date +%s) - $$(stat -c %Y "$$f")
          )) -le 5 && grep -q ''"ok": true'' "$$f"']
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 30s
    logging:
      driver: json-file
      options:
        max-size: 10m
        max-file: '3'
  s90-controller:
    image: ${CIC_IMAGE:-cic:latest}
    entrypoint: [python, -m, tools.demo.timewarp]
    command: [controller, --cid, '223', --id, '3', --scenario, /etc/cic/scenario/astazero.yaml, --intersection,
      /etc/cic/scenario/astazero-intersection.yaml, --whoami, S90, --gnss-id, '0', --can-id, '1', --predict, --eps-p,
      '1', --eps-v, '0.5', --jerk-max, '10']
    init: true
    restart: unless-stopped
    stop_grace_period: 10s
    labels:
      cic.vehicle: S90
      cic.service: controller
      cic.site: e3
    environment:
      CIC_TIME_WARP: ${CIC_TIME_WARP:-}
    volumes: ['${CIC_SCENARIO_DIR:-../scenarios}:/etc/cic/scenario:ro']
    networks: *id003
    healthcheck:
      test: [CMD-SHELL, 'f="$${CIC_HEALTH_FILE:-/tmp/cic-health.json}"; test $$(( $$(date +%s) - $$(stat -c %Y "$$f")
          )) -le 5 && grep -q ''"ok": true'' "$$f"']
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 30s
    logging:
      driver: json-file
      options:
        max-size: 10m
        max-file: '3'
  s90-comm_5g:
    image: ${CIC_IMAGE:-cic:latest}
    entrypoint: [python, -m, tools.demo.timewarp]
    command: [comm-5g, --cid, '223', --id, '4', --hermes, 'ws://hermes:8080/v1/vehicles', --whoami, S90, --vehicle-type,
      car, --automation, autonomous, --length, '4.6', --intersection, /etc/cic/scenario/astazero-intersection.yaml,
      --path, north_south, --gnss-id, '0', --controller-id, '3']
    init: true
    restart: unless-stopped
    stop_grace_period: 10s
    labels:
      cic.vehicle: S90
      cic.service: comm_5g
      cic.site: e3
    environment:
      CIC_TIME_WARP: ${CIC_TIME_WARP:-}
    volumes: ['${CIC_SCENARIO_DIR:-../scenarios}:/etc/cic/scenario:ro']
    networks:
      lan_s90: {}
      g5_e3: {}
    healthcheck:
      test: [CMD-SHELL, 'f="$${CIC_HEALTH_FILE:-/tmp/cic-health.json}"; test $$(( $$(date +%s) - $$(stat -c %Y "$$f")
          )) -le 5 && grep -q ''"ok": true'' "$$f"']
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 30s
    logging:
      driver: json-file
      options:
        max-size: 10m
        max-file: '3'
    depends_on: [hermes-e3]
  s90-recorder:
    image: ${CIC_IMAGE:-cic:latest}
    entrypoint: [python, -m, tools.demo.timewarp]
    command: [od4, record, --cid, '223', -o, /var/lib/cic/S90.rec]
    init: true
    restart: unless-stopped
    stop_grace_period: 10s
    labels:
      cic.vehicle: S90
      cic.service: recorder
      cic.site: e3
    environment:
      CIC_TIME_WARP: ${CIC_TIME_WARP:-}
    volumes: ['${CIC_SCENARIO_DIR:-../scenarios}:/etc/cic/scenario:ro', '${CIC_FLEET_OUT:-cic-fleet-data}:/var/lib/cic']
    networks: *id003
    healthcheck:
      test: [CMD-SHELL, test $$(( $$(date +%s) - $$(stat -c %Y /var/lib/cic/S90.rec) )) -le 15]
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 90s
    logging:
      driver: json-file
      options:
        max-size: 10m
        max-file: '3'
networks:
  backhaul:
    internal: true
  g5_e1:
    internal: true
  edge_e1: {}
  g5_e2:
    internal: true
  edge_e2: {}
  g5_e3:
    internal: true
  edge_e3: {}
  lan_fh16: {}
  lan_xc90: {}
  lan_s90: {}
volumes:
  cic-fleet-data: {}
