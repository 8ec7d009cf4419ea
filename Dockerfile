# One image for every freezeframe process (compose.yaml): host, cameras, workers, renderer, tools.
#   docker build -t freezeframe:local .
#   docker run --rm -p 7447:7447 -v ffdata:/data freezeframe:local host --data /data
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    FREEZEFRAME_MODELS=/opt/freezeframe/models \
    FREEZEFRAME_DATA=/data

# The project and its server extra (pycolmap, onnxruntime, rerun-sdk, PyAV, ...: all wheels
# that bundle their native libraries, so the slim base needs no system packages).
WORKDIR /src
COPY . /src
RUN pip install "/src[all]"

# The person-segmentation model, fetched and converted once at build time (not at run time).
RUN freezeframe models install

# Run as an ordinary user. /data is where compose mounts the shots volume (`--data /data`); it is
# no VOLUME here, so the cameras, which store nothing, do not each get an anonymous volume.
RUN useradd --create-home --uid 1000 freezeframe \
    && mkdir -p /data \
    && chown freezeframe /data \
    && chmod -R a+rX /opt/freezeframe
USER freezeframe
WORKDIR /data
EXPOSE 7447

ENTRYPOINT ["freezeframe"]
CMD ["--help"]
