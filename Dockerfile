# rodfeed gateway image: slim, runs as a non-root user, same service as systemd's.
#
#   docker build -t rodfeed .
#   docker run --network host -v /etc/rodfeed:/etc/rodfeed:ro -v rodfeed-state:/var/lib/rodfeed \
#       rodfeed
#
# SocketCAN interfaces live in the host's network namespace: --network host is what
# lets the container open can0 (bring it up on the host: ip link set can0 up type can
# bitrate 500000 restart-ms 100).
#
# Configuration: the service and the health check both read /etc/rodfeed/rodfeed.toml,
# so the health check looks at the state_dir the service writes. The image ships
# deploy/container.toml there (state on the volume, logs to stderr, the rest the
# shipped default: virtual CAN, no broker); the -v /etc/rodfeed mount replaces it with
# the operator's file. The image sets no RODFEED_* variable: those override the file,
# and would silently override a mounted one. Set them only deliberately, with -e.
# The mounted file must be readable by uid 10001 (the image's rodfeed user).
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
COPY --chmod=0644 deploy/container.toml /etc/rodfeed/rodfeed.toml
ENV PYTHONUNBUFFERED=1
USER 10001:10001
WORKDIR /var/lib/rodfeed
VOLUME ["/var/lib/rodfeed"]
HEALTHCHECK --interval=15s --timeout=5s --start-period=20s --retries=3 \
    CMD ["rodfeed", "health", "--config", "/etc/rodfeed/rodfeed.toml"]
ENTRYPOINT ["rodfeed"]
CMD ["run", "--config", "/etc/rodfeed/rodfeed.toml"]
