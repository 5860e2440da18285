# Two sites on one Docker host, joined only by the delay proxy, as a long-distance link would be:
#
#   master_site (internal)            slave_site (internal)
#   router_m <- master, web           router_s <- slave
#        ^                                 ^
#        +-------------- netem ------------+     (the only container on both networks)
#   web_public: web's port, published on 127.0.0.1 only
#
#   TELEOP_DELAY=0.25 docker compose up -d --build       # docker-compose v1 works the same way
#   docker compose down                                   # removes containers and networks
#
# Secured (mutual TLS on every link, access control by certificate identity), docs/deploy.md:
#   teleop secure init secrets --tls --mount-point /secrets
#   TELEOP_SECRETS=$PWD/secrets docker compose -f docker-compose.yml -f docker-compose.secure.yml up -d --build
#
# Everything is set by environment variables (defaults below) that become the same CLI flags as on
# bare metal; `docker compose config` shows the result. TELEOP_CLOCK=lockstep runs the sites on the
# proxy's lockstep clock (docs/transport.md): the run is then the in-process experiment's, exactly. The delay is changed at run time through
# the proxy's queryable (`<prefix>/netem/config`, docs/transport.md), e.g. from the web UI.
# Machines without a registry: scripts/make-base-image.sh, then BASE_IMAGE=teleop-base:bookworm.
#
# Zenoh: multicast scouting is off (the services' default; it does not cross bridges), gossip is
# off (zenoh#2090: routers listening on 0.0.0.0 advertise every container address, which peers
# then try one by one), and every session connects to an explicit endpoint.

x-image: &image
  image: ${TELEOP_IMAGE:-teleop-lab:latest}
  build:
    context: .
    args:
      BASE_IMAGE: ${BASE_IMAGE:-python:3.11-slim}
  restart: unless-stopped
  stop_grace_period: 10s
  logging:
    driver: json-file
    options: {max-size: "10m", max-file: "3"}

# Health check: every endpoint given (a router) answers a liveliness query for the key, i.e. the
# service is up and connected to its site's router. Started with the key and the endpoint(s).
x-alive: &alive >-
  import sys, zenoh;
  opts = (("mode", '"client"'), ("scouting/multicast/enabled", "false"), ("scouting/gossip/enabled", "false"));
  cs = [zenoh.Config() for _ in sys.argv[2:]];
  [c.insert_json5(k, v) for c in cs for k, v in opts];
  [c.insert_json5("connect/endpoints", '["' + ep + '"]') for c, ep in zip(cs, sys.argv[2:])];
  ss = [zenoh.open(c) for c in cs];
  ok = all([any(r.ok is not None for r in s.liveliness().get(sys.argv[1], timeout=2)) for s in ss]);
  [s.close() for s in ss];
  sys.exit(0 if ok else 1)

x-health: &health
  interval: 10s
  timeout: 8s
  retries: 3
  start_period: 120s   # failures do not count while starting; a success counts at once

services:
  router_m:
    <<: *image
    command: [router, -l, "tcp/0.0.0.0:7447", --cfg, "scouting/gossip/enabled:false",
              --prefix, "${TELEOP_PREFIX:-teleop}"]
    networks: [master_site]
    healthcheck:
      <<: *health
      interval: 3s
      test: [CMD, python3, -c, *alive, "${TELEOP_PREFIX:-teleop}/alive/router", "tcp/127.0.0.1:7447"]

  router_s:
    <<: *image
    command: [router, -l, "tcp/0.0.0.0:7447", --cfg, "scouting/gossip/enabled:false",
              --prefix, "${TELEOP_PREFIX:-teleop}"]
    networks: [slave_site]
    healthcheck:
      <<: *health
      interval: 3s
      test: [CMD, python3, -c, *alive, "${TELEOP_PREFIX:-teleop}/alive/router", "tcp/127.0.0.1:7447"]

  master:
    <<: *image
    command: [master, --scenario, "${TELEOP_SCENARIO:-paper-2dof-sine}",
              -m, client, -e, "tcp/router_m:7447", --cfg, "scouting/gossip/enabled:false",
              --prefix, "${TELEOP_PREFIX:-teleop}", --log-level, "${TELEOP_LOG_LEVEL:-INFO}"]
    environment:
      TELEOP_CLOCK: "${TELEOP_CLOCK:-realtime}"
    networks: [master_site]
    depends_on:
      router_m: {condition: service_healthy}
    healthcheck:
      <<: *health
      test: [CMD, python3, -c, *alive, "${TELEOP_PREFIX:-teleop}/alive/master", "tcp/router_m:7447"]

  slave:
    <<: *image
    command: [slave, --scenario, "${TELEOP_SCENARIO:-paper-2dof-sine}",
              -m, client, -e, "tcp/router_s:7447", --cfg, "scouting/gossip/enabled:false",
              --prefix, "${TELEOP_PREFIX:-teleop}", --log-level, "${TELEOP_LOG_LEVEL:-INFO}"]
    environment:
      TELEOP_CLOCK: "${TELEOP_CLOCK:-realtime}"
    networks: [slave_site]
    depends_on:
      router_s: {condition: service_healthy}
    healthcheck:
      <<: *health
      test: [CMD, python3, -c, *alive, "${TELEOP_PREFIX:-teleop}/alive/slave", "tcp/router_s:7447"]

  # The long-distance link: a peer connected to both routers, so both sites reach it and it
  # reaches both, while no other container can reach the other site.
  netem:
    <<: *image
    command: [netem, -m, peer, -e, "tcp/router_m:7447", -e, "tcp/router_s:7447",
              --cfg, "scouting/gossip/enabled:false", --prefix, "${TELEOP_PREFIX:-teleop}",
              --jitter, "${TELEOP_JITTER:-0}", --loss, "${TELEOP_LOSS:-0}",
              --scenario, "${TELEOP_SCENARIO:-paper-2dof-sine}"]   # the run's seed and dt, as the sites
    environment:
      TELEOP_DELAY: "${TELEOP_DELAY:-0.25}"   # one way, both directions; the paper's T
      TELEOP_DELAY_FORWARD: "${TELEOP_DELAY_FORWARD:-}"   # master -> slave on its own (T1); empty: TELEOP_DELAY
      TELEOP_DELAY_BACK: "${TELEOP_DELAY_BACK:-}"         # slave -> master on its own (T2); empty: TELEOP_DELAY
      TELEOP_CLOCK: "${TELEOP_CLOCK:-realtime}"
      TELEOP_PACE: "${TELEOP_PACE:-0}"   # lockstep: simulated s per wall s at most (1 to drive it from the page)
    networks: [master_site, slave_site]
    depends_on:
      router_m: {condition: service_healthy}
      router_s: {condition: service_healthy}
    healthcheck:
      <<: *health
      test: [CMD, python3, -c, *alive, "${TELEOP_PREFIX:-teleop}/alive/netem",
             "tcp/router_m:7447", "tcp/router_s:7447"]

  web:
    <<: *image
    command: [web, --host, "0.0.0.0", --port, "8080", --scenario, "${TELEOP_SCENARIO:-paper-2dof-sine}",
              -e, "tcp/router_m:7447", --cfg, "scouting/gossip/enabled:false",
              --prefix, "${TELEOP_PREFIX:-teleop}"]
    environment:
      TELEOP_CLOCK: "${TELEOP_CLOCK:-realtime}"   # on lockstep the page also sets the proxy's pace
    networks: [master_site, web_public]
    ports:
      - "127.0.0.1:${TELEOP_WEB_PORT:-8080}:8080"   # loopback only: tunnel (ssh -L) to reach it
    depends_on:
      router_m: {condition: service_healthy}
    healthcheck:
      <<: *health
      test: [CMD, python3, -c, "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8080/', timeout=5)"]

networks:
  # internal: no gateway, no way out, and no route to the other site except through netem.
  master_site: {internal: true}
  slave_site: {internal: true}
  web_public: {}
