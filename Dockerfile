# One image for every colonypick service (compose.yaml picks the command), holding the same wheel
# a lab installs with pip.
#   docker build -t colonypick:latest .
# TORCH_INDEX selects the torch build: the CPU wheels by default; empty (--build-arg TORCH_INDEX=)
# takes PyPI's torch, a CUDA build, for the GPU box. constraints.txt pins the version either way.

# The wheel, built from the packaged folders only (pyproject.toml's package-dir).
FROM python:3.11-slim-bookworm AS wheel
WORKDIR /src
COPY pyproject.toml README.md ./
COPY colonypick ./colonypick
COPY schemas ./schemas
COPY services ./services
COPY robots ./robots
COPY firmware ./firmware
RUN pip wheel --no-cache-dir --no-deps -w /dist .

FROM python:3.11-slim-bookworm

ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
ARG EXTRAS=all

# The AVR toolchain and simavr build and run the real firmware for the `sim` profile; glib is
# what OpenCV headless still links against.
RUN apt-get update \
    && apt-get install -y --no-install-recommends \
        gcc-avr avr-libc arduino-core-avr simavr libsimavr-dev libelf-dev pkg-config gcc libc6-dev make \
        libglib2.0-0 \
    && rm -rf /var/lib/apt/lists/*

COPY constraints.txt /tmp/constraints.txt
COPY --from=wheel /dist /tmp/dist
RUN pip install --no-cache-dir ${TORCH_INDEX:+--extra-index-url "$TORCH_INDEX"} \
        -c /tmp/constraints.txt "$(ls /tmp/dist/colonypick-*.whl)[${EXTRAS}]" \
    && rm -rf /tmp/dist

RUN useradd --create-home --uid 1000 --groups dialout,video colonypick \
    && mkdir -p /app/runs /app/config && chown -R colonypick /app
USER colonypick
# site-packages is read-only for this user: the firmware builds into its cache, once, here, so
# arm-sim starts at once and a broken toolchain fails the image build, not the stack.
ENV HOME=/home/colonypick XDG_CACHE_HOME=/home/colonypick/.cache PYTHONUNBUFFERED=1
RUN python -c "from colonypick.services.arm.simavr import build; print(build().summary())"
WORKDIR /app

EXPOSE 7447
STOPSIGNAL SIGTERM
CMD ["colonypick", "--help"]
