# The two-site stack of docker-compose.yml with mutual TLS on every link and access control by
# certificate identity: layered on it, it changes how each container connects, nothing else.
#
#   teleop secure init secrets --tls --mount-point /secrets        # once: a CA, a certificate per node
#   TELEOP_SECRETS=$PWD/secrets docker compose -f docker-compose.yml -f docker-compose.secure.yml up -d
#
# Each router listens only on tls/ and demands a client certificate signed by the deployment's CA
# (enable_mtls); its access control is deploy/zenoh/router.json5's, with subjects named by the
# certificate's common name (CN master writes master/state, CN netem the link keys, CN web the
# operator's keys; docs/reliability.md). A container without a certificate of that CA cannot open
# a session at either site; one with another node's certificate can write only what that node may.
# Every container mounts the CA certificate and its own certificate and key, nothing else.

x-tls-alive: &tls-alive >-
  import sys, zenoh;
  c = zenoh.Config.from_file(sys.argv[2]);
  c.insert_json5("connect/endpoints", '["' + sys.argv[3] + '"]');
  s = zenoh.open(c);
  ok = any(r.ok is not None for r in s.liveliness().get(sys.argv[1], timeout=2));
  s.close();
  sys.exit(0 if ok else 1)

services:
  router_m:
    command: [router, -c, /secrets/tls-router.json5, -l, "tls/0.0.0.0:7447",
              --cfg, 'transport/link/tls/listen_certificate:"/secrets/router_m.pem"',
              --cfg, 'transport/link/tls/listen_private_key:"/secrets/router_m-key.pem"',
              --prefix, "${TELEOP_PREFIX:-teleop}"]
    volumes:
      - "${TELEOP_SECRETS:?run teleop secure init DIR --tls --mount-point /secrets, then set TELEOP_SECRETS=DIR}/tls-router.json5:/secrets/tls-router.json5:ro"
      - "${TELEOP_SECRETS}/ca.pem:/secrets/ca.pem:ro"
      - "${TELEOP_SECRETS}/router_m.pem:/secrets/router_m.pem:ro"
      - "${TELEOP_SECRETS}/router_m-key.pem:/secrets/router_m-key.pem:ro"
      # The health check looks as the read-only monitor.
      - "${TELEOP_SECRETS}/tls-monitor.json5:/secrets/tls-monitor.json5:ro"
      - "${TELEOP_SECRETS}/monitor.pem:/secrets/monitor.pem:ro"
      - "${TELEOP_SECRETS}/monitor-key.pem:/secrets/monitor-key.pem:ro"
    healthcheck:
      test: [CMD, python3, -c, *tls-alive, "${TELEOP_PREFIX:-teleop}/alive/router", /secrets/tls-monitor.json5,
             "tls/router_m:7447"]

  router_s:
    command: [router, -c, /secrets/tls-router.json5, -l, "tls/0.0.0.0:7447",
              --cfg, 'transport/link/tls/listen_certificate:"/secrets/router_s.pem"',
              --cfg, 'transport/link/tls/listen_private_key:"/secrets/router_s-key.pem"',
              --prefix, "${TELEOP_PREFIX:-teleop}"]
    volumes:
      - "${TELEOP_SECRETS}/tls-router.json5:/secrets/tls-router.json5:ro"
      - "${TELEOP_SECRETS}/ca.pem:/secrets/ca.pem:ro"
      - "${TELEOP_SECRETS}/router_s.pem:/secrets/router_s.pem:ro"
      - "${TELEOP_SECRETS}/router_s-key.pem:/secrets/router_s-key.pem:ro"
      - "${TELEOP_SECRETS}/tls-monitor.json5:/secrets/tls-monitor.json5:ro"
      - "${TELEOP_SECRETS}/monitor.pem:/secrets/monitor.pem:ro"
      - "${TELEOP_SECRETS}/monitor-key.pem:/secrets/monitor-key.pem:ro"
    healthcheck:
      test: [CMD, python3, -c, *tls-alive, "${TELEOP_PREFIX:-teleop}/alive/router", /secrets/tls-monitor.json5,
             "tls/router_s:7447"]

  master:
    command: [master, --scenario, "${TELEOP_SCENARIO:-paper-2dof-sine}", -c, /secrets/tls-master.json5,
              -e, "tls/router_m:7447", --prefix, "${TELEOP_PREFIX:-teleop}", --log-level, "${TELEOP_LOG_LEVEL:-INFO}"]
    volumes:
      - "${TELEOP_SECRETS}/tls-master.json5:/secrets/tls-master.json5:ro"
      - "${TELEOP_SECRETS}/ca.pem:/secrets/ca.pem:ro"
      - "${TELEOP_SECRETS}/master.pem:/secrets/master.pem:ro"
      - "${TELEOP_SECRETS}/master-key.pem:/secrets/master-key.pem:ro"
    healthcheck:
      test: [CMD, python3, -c, *tls-alive, "${TELEOP_PREFIX:-teleop}/alive/master", /secrets/tls-master.json5,
             "tls/router_m:7447"]

  slave:
    command: [slave, --scenario, "${TELEOP_SCENARIO:-paper-2dof-sine}", -c, /secrets/tls-slave.json5,
              -e, "tls/router_s:7447", --prefix, "${TELEOP_PREFIX:-teleop}", --log-level, "${TELEOP_LOG_LEVEL:-INFO}"]
    volumes:
      - "${TELEOP_SECRETS}/tls-slave.json5:/secrets/tls-slave.json5:ro"
      - "${TELEOP_SECRETS}/ca.pem:/secrets/ca.pem:ro"
      - "${TELEOP_SECRETS}/slave.pem:/secrets/slave.pem:ro"
      - "${TELEOP_SECRETS}/slave-key.pem:/secrets/slave-key.pem:ro"
    healthcheck:
      test: [CMD, python3, -c, *tls-alive, "${TELEOP_PREFIX:-teleop}/alive/slave", /secrets/tls-slave.json5,
             "tls/router_s:7447"]

  # The long-distance link: a peer with one certificate, dialling both sites' routers over TLS.
  netem:
    command: [netem, -c, /secrets/tls-netem.json5, -m, peer, -e, "tls/router_m:7447", -e, "tls/router_s:7447",
              --prefix, "${TELEOP_PREFIX:-teleop}", --jitter, "${TELEOP_JITTER:-0}", --loss, "${TELEOP_LOSS:-0}",
              --scenario, "${TELEOP_SCENARIO:-paper-2dof-sine}"]
    volumes:
      - "${TELEOP_SECRETS}/tls-netem.json5:/secrets/tls-netem.json5:ro"
      - "${TELEOP_SECRETS}/ca.pem:/secrets/ca.pem:ro"
      - "${TELEOP_SECRETS}/netem.pem:/secrets/netem.pem:ro"
      - "${TELEOP_SECRETS}/netem-key.pem:/secrets/netem-key.pem:ro"
    healthcheck:
      test: [CMD, python3, -c, *tls-alive, "${TELEOP_PREFIX:-teleop}/alive/netem", /secrets/tls-netem.json5,
             "tls/router_m:7447"]

  web:
    command: [web, --host, "0.0.0.0", --port, "8080", --scenario, "${TELEOP_SCENARIO:-paper-2dof-sine}",
              -c, /secrets/tls-web.json5, -e, "tls/router_m:7447", --prefix, "${TELEOP_PREFIX:-teleop}"]
    volumes:
      - "${TELEOP_SECRETS}/tls-web.json5:/secrets/tls-web.json5:ro"
      - "${TELEOP_SECRETS}/ca.pem:/secrets/ca.pem:ro"
      - "${TELEOP_SECRETS}/web.pem:/secrets/web.pem:ro"
      - "${TELEOP_SECRETS}/web-key.pem:/secrets/web-key.pem:ro"
