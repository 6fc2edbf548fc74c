# syntax=docker/dockerfile:1
# trackerd service image: CUDA runtime base (the NVIDIA Container Toolkit injects the driver's libcuda),
# non-root user, the package installed, `trackerd run` as entry point.
#   docker build -t trackerd .
#   docker run --gpus all --init --restart on-failure -v /etc/trackerd:/etc/trackerd:ro \
#       -v trackerd-cache:/var/cache/trackerd -p 127.0.0.1:5555:5555 trackerd
FROM nvidia/cuda:12.6.3-runtime-ubuntu24.04 AS base
ENV DEBIAN_FRONTEND=noninteractive PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PYTHONUNBUFFERED=1
RUN apt-get update && apt-get install -y --no-install-recommends python3 python3-venv python3-dev build-essential \
    && rm -rf /var/lib/apt/lists/*
RUN python3 -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH

FROM base AS build
COPY pyproject.toml README.md /src/
COPY trackerd /src/trackerd
COPY config /src/config
RUN pip install /src
# compile the CPU kernels portably and the CUDA kernels ahead of time (NVRTC is inside warp-lang)
ENV WARP_CACHE_PATH=/opt/warp-cache
RUN python -c "import warp as wp; wp.config.cpu_compiler_flags=''; wp.init(); \
from trackerd.track.engine import KERNEL_MODULES; [wp.compile_aot_module(m, arch=[80, 86, 89, 90]) for m in KERNEL_MODULES]"

FROM base
RUN useradd --system --uid 10001 --create-home --home-dir /var/lib/trackerd trackerd \
    && mkdir -p /etc/trackerd /var/cache/trackerd /run/trackerd && chown trackerd:trackerd /var/cache/trackerd /run/trackerd
COPY --from=build /opt/venv /opt/venv
COPY --from=build --chown=trackerd:trackerd /opt/warp-cache /var/cache/trackerd/warp
COPY config /opt/trackerd/config
ENV WARP_CACHE_PATH=/var/cache/trackerd/warp \
    NVIDIA_VISIBLE_DEVICES=all NVIDIA_DRIVER_CAPABILITIES=compute,utility
USER trackerd
WORKDIR /var/lib/trackerd
EXPOSE 5555
STOPSIGNAL SIGTERM
ENTRYPOINT ["trackerd", "run"]
CMD ["-c", "/etc/trackerd/trackerd.yaml"]
