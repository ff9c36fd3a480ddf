# rodfeed gateway image: slim, runs as a non-root user, same service as systemd's.
#
#   docker build -t rodfeed .
#   docker run --network host -v /etc/rodfeed:/etc/rodfeed:ro -v rodfeed-state:/var/lib/rodfeed \
#       rodfeed run --config /etc/rodfeed/rodfeed.toml
#
# SocketCAN interfaces live in the host's network namespace: --network host is what
# lets the container open can0 (bring it up on the host: ip link set can0 up type can
# bitrate 500000 restart-ms 100). Without a config file the shipped default runs
# (virtual CAN, no broker), which is what the health check of a bare image sees.
FROM python:3.11-slim-bookworm AS build
WORKDIR /src
COPY pyproject.toml README.md ./
COPY compensation ./compensation
COPY config ./config
COPY drivers ./drivers
COPY gateway ./gateway
RUN pip install --no-cache-dir --prefix=/install .

FROM python:3.11-slim-bookworm
RUN groupadd --system --gid 10001 rodfeed \
    && useradd --system --uid 10001 --gid rodfeed --home-dir /var/lib/rodfeed --shell /usr/sbin/nologin rodfeed \
    && mkdir -p /var/lib/rodfeed /var/log/rodfeed /etc/rodfeed \
    && chown rodfeed:rodfeed /var/lib/rodfeed /var/log/rodfeed
COPY --from=build /install /usr/local
ENV PYTHONUNBUFFERED=1 \
    RODFEED_PATHS__STATE_DIR=/var/lib/rodfeed \
    RODFEED_PATHS__LOG_DIR=/var/log/rodfeed \
    RODFEED_COMPENSATION__MODEL=/var/lib/rodfeed/model.json
USER 10001:10001
WORKDIR /var/lib/rodfeed
VOLUME ["/var/lib/rodfeed"]
HEALTHCHECK --interval=15s --timeout=5s --start-period=20s --retries=3 CMD ["rodfeed", "health"]
ENTRYPOINT ["rodfeed"]
CMD ["run"]
