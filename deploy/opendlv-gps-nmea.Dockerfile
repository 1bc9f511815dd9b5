# The real OpenDLV GNSS proxy, opendlv-device-gps-nmea, on the project's base image: the one OpenDLV
# microservice a vehicle's compose file can swap in for gnss_proxy (`cic vehicle swap gnss_proxy IMAGE
# --command --cid=CID --id=0 --nmea_ip=IP --nmea_port=PORT`).  Built by scripts/build-opendlv-image from a
# context that holds only the binary (scripts/build-opendlv-gps-nmea builds it from ../shared/opendlv/):
# the binary is GPL-3.0, test material for this Apache-2.0 project, so this image is for local use and
# nothing of its source enters the repository.  It links libstdc++ statically and needs only glibc.
ARG BASE_IMAGE=python:3.11-slim
FROM ${BASE_IMAGE}
ARG BUILD=unknown
LABEL org.opencontainers.image.title="opendlv-device-gps-nmea" \
      org.opencontainers.image.licenses="GPL-3.0-only" \
      org.opencontainers.image.source="chalmers-revere/opendlv-device-gps-nmea" \
      cic.opendlv.build="${BUILD}"
COPY opendlv-device-gps-nmea /usr/local/bin/opendlv-device-gps-nmea
RUN /usr/local/bin/opendlv-device-gps-nmea --help >/dev/null 2>&1 || [ $? -eq 1 ]
USER 10001:10001
ENTRYPOINT ["/usr/local/bin/opendlv-device-gps-nmea"]
