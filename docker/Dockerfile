# Station image: compass-rig built from this checkout on Debian 12.
#   docker build -f docker/Dockerfile -t compass-rig .
#   docker run --rm compass-rig demo
#   docker run --rm --device /dev/ttyUSB0 -v /srv/rig:/data \
#       -v /run/lock/compass-rig:/run/lock/compass-rig compass-rig \
#       run --config /data/station.toml --unit SN1234 --db /data/line.db
# (the lock directory mounted from the host: runs in other containers, or on the host, then
# see each other's claims on the table and the port; docs/station.md)
# Dependencies come from scripts/setup.sh, the one place the package list lives.
FROM debian:12 AS build
WORKDIR /src
COPY scripts/setup.sh scripts/setup.sh
RUN bash scripts/setup.sh && rm -rf /var/lib/apt/lists/*
COPY . .
RUN rm -rf build && bash scripts/build.sh && ctest --test-dir build --output-on-failure -j2

FROM debian:12
# Runtime libraries only (the -dev packages of setup.sh pull these in at build time).
RUN apt-get update -qq \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
      libmodbus5 libserialport0 libsqlite3-0 libssl3 libfmt9 mbpoll sqlite3 \
 && rm -rf /var/lib/apt/lists/*
COPY --from=build /src/build/rig/compass-rig /usr/local/bin/compass-rig
ENV COMPASS_RIG_LOCK_DIR=/run/lock/compass-rig
WORKDIR /data
ENTRYPOINT ["compass-rig"]
CMD ["--help"]
