# One image for every colonypick service (compose.yaml picks the command).
#   docker build -t colonypick:latest .
# TORCH_INDEX selects the torch build: the CPU wheels by default (Jetson: use NVIDIA's JetPack
# wheels; a CUDA box: https://download.pytorch.org/whl/cu124).
FROM python:3.11-slim-bookworm

ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
ARG EXTRAS=all

# The AVR toolchain and simavr build and run the real firmware for the `sim` profile; libgl and
# glib are what OpenCV headless still links against.
RUN apt-get update \
    && apt-get install -y --no-install-recommends \
        gcc-avr avr-libc arduino-core-avr simavr libsimavr-dev libelf-dev pkg-config gcc libc6-dev make \
        libglib2.0-0 \
    && rm -rf /var/lib/apt/lists/*

RUN useradd --create-home --uid 1000 --groups dialout,video colonypick
WORKDIR /app

COPY pyproject.toml README.md ./
COPY schemas ./schemas
COPY services ./services
COPY robots ./robots
COPY firmware ./firmware
RUN pip install --no-cache-dir --extra-index-url "${TORCH_INDEX}" ".[${EXTRAS}]"

RUN mkdir -p /app/runs /app/config && chown -R colonypick /app
USER colonypick

ENV PYTHONUNBUFFERED=1
EXPOSE 7447
STOPSIGNAL SIGTERM
CMD ["colonypick", "--help"]
