# Registrar: API (`registrar serve`) or worker (`registrar worker`) from one image.
FROM python:3.11-slim-bookworm

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    REGISTRAR_HOST=0.0.0.0 \
    REGISTRAR_PORT=8000 \
    REGISTRAR_DATA_DIR=/data \
    NUMBA_CACHE_DIR=/app/numba-cache \
    MPLCONFIGDIR=/tmp/matplotlib

# libgomp1: OpenMP runtime of ITK/elastix wheels; libglib2.0-0: python-gdcm's runtime.
RUN apt-get update \
    && apt-get install -y --no-install-recommends libgomp1 libglib2.0-0 \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /app
COPY pyproject.toml constraints.txt README.md ./
COPY service ./service
COPY worker ./worker
# Pinned install; plain SimpleITK is kept out by constraints.txt (it would replace SimpleITK-SimpleElastix).
RUN pip install -c constraints.txt . \
    && python -c "import SimpleITK, sys; sys.exit(0 if hasattr(SimpleITK, 'ElastixImageFilter') else 1)"

RUN useradd --system --uid 10001 --home-dir /data --shell /usr/sbin/nologin registrar \
    && mkdir -p /data /app/numba-cache && chown registrar:registrar /data /app/numba-cache
USER registrar
# The numba kernels compiled into the image (not the /data volume, which starts empty): a first worker loads them.
# numba compiles again, once, on a CPU other than the build machine's (readiness waits for it).
RUN registrar warm-up
VOLUME ["/data"]
EXPOSE 8000

HEALTHCHECK --interval=30s --timeout=5s --start-period=20s --retries=3 \
    CMD python -c "import os, urllib.request; urllib.request.urlopen(f'http://127.0.0.1:{os.environ.get(\"REGISTRAR_PORT\", \"8000\")}/healthz', timeout=4)" || exit 1

ENTRYPOINT ["registrar"]
CMD ["serve"]
