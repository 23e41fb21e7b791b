# A local stand-in for python:3.11-slim on a machine that cannot pull from a registry: Debian bookworm's
# python3.11 (with its headers, as the real image has) on a debootstrapped base (scripts/container/standin_base.sh).
FROM localhost/debian:bookworm-slim
RUN apt-get update \
    && apt-get install -y --no-install-recommends python3 python3-venv python3-dev ca-certificates \
    && update-ca-certificates \
    && ln -sf /usr/bin/python3 /usr/bin/python \
    && rm -rf /var/lib/apt/lists/*
ENV PIP_CERT=/etc/ssl/certs/ca-certificates.crt
