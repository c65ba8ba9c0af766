# Station image: compass-rig built from this checkout on Debian 12.
#   docker build -f docker/Dockerfile -t compass-rig .
#   docker run --rm compass-rig demo
#   docker run --rm --device /dev/ttyUSB0 -v /srv/rig:/data \
#       -v /run/lock/compass-rig:/run/lock/compass-rig compass-rig \
#       run --config /data/station.toml --unit SN1234 --db /data/line.db
# (the lock directory mounted from the host: runs in other containers, or on the host, then
# see each other's claims on the table and the port; docs/station.md)
# Dependencies come from scripts/setup.sh, the one place the package lists live (build and
# runtime): the build stage gets the test packages too (chromium for the operator panel's
# browser tests, postgresql for the line store's), the station image only the runtime list.
FROM debian:12 AS build
WORKDIR /src
COPY scripts/setup.sh scripts/setup.sh
RUN bash scripts/setup.sh && rm -rf /var/lib/apt/lists/*
COPY . .
# The tests include scripts/check-runtime-deps.sh: every shared library the binary loads must
# come from setup.sh's runtime list, which is all the stage below installs.
RUN rm -rf build && bash scripts/build.sh && ctest --test-dir build --output-on-failure -j2 \
 && bash scripts/check-runtime-deps.sh build/rig/compass-rig

FROM debian:12
# Runtime packages only, from the same list (setup.sh --runtime): libmodbus5, libpq5 (loaded when
# a command uses the line-wide PostgreSQL store) and the station tools; SQLite, OpenSSL,
# libserialport, fmt, toml++ and the C++ runtime are linked in.
COPY scripts/setup.sh /tmp/setup.sh
RUN bash /tmp/setup.sh --runtime && rm -rf /var/lib/apt/lists/* /tmp/setup.sh
COPY --from=build /src/build/rig/compass-rig /usr/local/bin/compass-rig
RUN compass-rig --version
ENV COMPASS_RIG_LOCK_DIR=/run/lock/compass-rig
WORKDIR /data
ENTRYPOINT ["compass-rig"]
CMD ["--help"]
