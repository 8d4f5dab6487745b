# The simulator as a container image. From the repository root:
#   docker build -f docker/Dockerfile -t sitl .
#   docker/make_secrets.sh                                  # TLS and user/password, once
#   docker run --rm -v $PWD/docker/secrets:/secrets:ro -p 127.0.0.1:7447:7447 sitl
#   sitl remote --connect tls/localhost:7447 --zenoh-config docker/secrets/zenoh-host.json5 list
#   docker run --rm -v $PWD/docker/secrets:/secrets:ro sitl run --scenario c172_five \
#       --start air --zenoh-config /secrets/zenoh.json5 --zenoh-connect tls/ROUTER:7447
# docker/compose.yaml runs a whole stack (a Zenoh router, two simulators, the view).
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    XDG_CACHE_HOME=/var/cache/sitl

WORKDIR /opt/sitl
# Only what the package needs (docker/Dockerfile.dockerignore keeps .venv and the rest out
# of the build context too).
COPY pyproject.toml README.md ./
COPY sitl ./sitl
COPY vehicles ./vehicles
COPY scenery ./scenery
COPY bridge ./bridge
RUN pip install . \
    && useradd --system --create-home --home-dir /home/sitl sitl \
    && mkdir -p "$XDG_CACHE_HOME" \
    # compile the physics once, into the image: containers start flying at once
    && python -c "from sitl import scenario, sim; s = sim.Simulation(scenario.load('c172_five', start='air')); s.step(2); s.outputs()" \
    && chown -R sitl:sitl "$XDG_CACHE_HOME"

USER sitl
# 7447 Zenoh, 5762/5763 MAVLink (TCP/UDP), 7000 the browser view
EXPOSE 7447 5762 5763/udp 7000
ENTRYPOINT ["sitl"]
# In a container the endpoints must listen on every interface to be reachable; Zenoh
# there only with TLS and user/password (a listener other machines reach refuses to
# start without a lock unless told --insecure).
CMD ["run", "--start", "air", "--mavlink-bind", "0.0.0.0", "--zenoh-listen", "tls/0.0.0.0:7447", "--zenoh-config", "/secrets/zenoh.json5"]
