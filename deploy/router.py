"""One Zenoh router per host, run from Python (`python -m deploy.router --config F --host H`; zenohd is not on
PyPI). Its configuration comes from the deployment's [zenoh] section: the listen endpoints, multicast
scouting off, optional TLS / mTLS, and the access-control list.

Where it listens: on the endpoint the deployment names for its host (`[zenoh.routers]`, the address the
other hosts' routers connect to) and on the same port on loopback, where its own host's services connect
(common/deployment.py). It connects to every other host's router, presenting its own certificate, so with
mTLS the routers authenticate each other too.

ACL (DESIGN.md 9, "Security"), default deny, enforced on every message a link brings in (ingress):
- subjects are the common names of the certificates (so the ACL needs mTLS) AND, for services, the `lo`
  interface: a role's rights hold only for a session of this host, on loopback. A certificate used from
  another host (whatever its role) gets the rights of nothing, because the only non-loopback sessions a
  router accepts rights for are the other routers (common name "router");
- everyone may subscribe and query; only the roles this host runs may put, each on its own keys (the policy
  server chunks, operators commands and episode events, drivers state, clock, world and episode marks,
  cameras frames);
- presence: only a service's own role may hold its liveliness token `biact/<rig>/alive/<service>` and its
  status queryable `biact/<rig>/status/<service>` and answer on it (issue 12, finding 9: a camera could
  otherwise pose as the policy server);
- the other routers bring in what the roles of *their* hosts may put and declare, nothing more, so a
  subverted host cannot command another host's arms through its router;
- what leaves a router (egress) is not filtered: whatever came in legitimately may be delivered.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import threading
from pathlib import Path
from typing import Any

from common.deployment import local_router_endpoint, split_endpoint
from common.errors import ConfigError
from common.sd_notify import Notifier
from deploy.deployment import SIM_DEPLOYMENT, Deployment, load_deployment

log = logging.getLogger("biact.router")

ROUTER_NAME = "router"  # the common name of every router's certificate
LOOPBACK_INTERFACE = "lo"  # Linux; where a host's own services reach its router


class RoleRights:
    """What one host role may do on the network: its [zenoh.acl] list of certificate names (default: its
    service name), the service name of its token and status, and the keys it may put."""

    def __init__(self, acl_key: str, service: str, puts: list[str]) -> None:
        self.acl_key, self.service, self.puts = acl_key, service, puts

    def names(self, acl: dict[str, Any]) -> list[str]:
        return [str(n) for n in acl.get(self.acl_key, [self.service])]

    def presence(self) -> list[str]:
        return [f"biact/*/alive/{self.service}", f"biact/*/status/{self.service}"]


RIGHTS: dict[str, RoleRights] = {
    "arm": RoleRights(
        # drivers also put episode "mark"s (stage success in sim)
        "drivers", "arm_driver",
        ["biact/*/arm/*/state", "biact/*/clock", "biact/*/sim/world", "biact/*/episode"],
    ),
    "camera": RoleRights("cameras", "camera", ["biact/*/camera/*"]),
    "recorder": RoleRights("readers", "recorder", []),
    "policy": RoleRights("policy", "policy", ["biact/*/arm/*/chunk"]),
    "operator": RoleRights("operators", "operator", ["biact/*/cmd", "biact/*/episode"]),
}
_READ = ["declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query"]
_PRESENCE = ["liveliness_token", "declare_queryable", "reply"]
_ALL = ["put", "delete", "reply", "query", "declare_subscriber", "declare_queryable", "liveliness_token",
        "liveliness_query", "declare_liveliness_subscriber"]


def _service_roles(dep: Deployment, hosts: list[str]) -> list[str]:
    return sorted({r for h in hosts for r in dep.hosts[h].roles if r in RIGHTS})


def acl_config(dep: Deployment, host: str) -> dict[str, Any]:
    """The access_control section of host `host`'s router (see the module docstring)."""
    acl = dep.zenoh.get("acl", {})
    everyone: list[str] = []
    rules: list[dict[str, Any]] = [
        {"id": "read", "permission": "allow", "flows": ["ingress"], "messages": _READ,
         "key_exprs": ["biact/**"]},
        {"id": "deliver", "permission": "allow", "flows": ["egress"], "messages": _ALL,
         "key_exprs": ["biact/**"]},
    ]
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for role in _service_roles(dep, [host]):
        rights = RIGHTS[role]
        subject = f"local_{role}"
        subjects.append({"id": subject, "cert_common_names": rights.names(acl),
                         "interfaces": [LOOPBACK_INTERFACE]})
        everyone.append(subject)
        own = [f"presence_{role}"]
        rules.append({"id": f"presence_{role}", "permission": "allow", "flows": ["ingress"],
                      "messages": _PRESENCE, "key_exprs": rights.presence()})
        if rights.puts:
            rules.append({"id": f"put_{role}", "permission": "allow", "flows": ["ingress"],
                          "messages": ["put", "delete"], "key_exprs": rights.puts})
            own.append(f"put_{role}")
        policies.append({"rules": own, "subjects": [subject]})
    others = [h for h in dep.zenoh.get("routers", {}) if h != host]
    if others:
        remote = [RIGHTS[r] for r in _service_roles(dep, others)]
        puts = sorted({k for r in remote for k in r.puts})
        presence = sorted({k for r in remote for k in r.presence()})
        subjects.append({"id": "routers", "cert_common_names": [ROUTER_NAME]})
        everyone.append("routers")
        own = []
        if puts:
            rules.append({"id": "from_routers_put", "permission": "allow", "flows": ["ingress"],
                          "messages": ["put", "delete"], "key_exprs": puts})
            own.append("from_routers_put")
        if presence:
            rules.append({"id": "from_routers_presence", "permission": "allow", "flows": ["ingress"],
                          "messages": _PRESENCE, "key_exprs": presence})
            own.append("from_routers_presence")
        if own:
            policies.append({"rules": own, "subjects": ["routers"]})
    if everyone:
        policies.append({"rules": ["read", "deliver"], "subjects": everyone})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def tls_config(dep: Deployment, service: str) -> dict[str, Any]:
    """transport/link/tls of a router: the same certificate to accept links and to open them (to the
    other hosts' routers), so with mTLS both ends of a router-to-router link are authenticated."""
    tls = dep.zenoh.get("tls", {})
    cert_dir = Path(tls.get("cert_dir", "deploy/certs"))
    cert, key = str(cert_dir / f"{service}.pem"), str(cert_dir / f"{service}.key")
    return {
        "root_ca_certificate": str(tls.get("ca", cert_dir / "ca.pem")),
        "listen_certificate": cert,
        "listen_private_key": key,
        "connect_certificate": cert,
        "connect_private_key": key,
        "enable_mtls": bool(tls.get("mutual", False)),
    }


def router_config(dep: Deployment, host: str, connect: list[str] | None = None) -> dict[str, Any]:
    """The router's Zenoh configuration as a dict of json5 paths -> values (inserted one by one).
    connect: the endpoints of the other routers, when not the ones the file names (`biact up netns` routes
    a link through its impairment relay)."""
    file = str(dep.path)
    endpoint = dep.router_endpoint(host)
    if endpoint is None:
        raise ConfigError(file, f"zenoh.routers.{host}", "no router endpoint for this host")
    where = f"zenoh.routers.{host}"
    _, addr, _ = split_endpoint(endpoint, file, where)
    if addr in ("0.0.0.0", "::", ""):
        raise ConfigError(file, where, f"got {endpoint!r}: a router listens on its host's address, not "
                          "on all interfaces", "e.g. tls/10.0.0.2:7447")
    tls_on = bool(dep.zenoh.get("tls", {}).get("enabled", False))
    acl_on = bool(dep.zenoh.get("acl", {}).get("enabled", False))
    if tls_on and not endpoint.startswith("tls/"):
        raise ConfigError(file, where, "TLS is enabled: use a tls/ endpoint")
    if acl_on and not (tls_on and dep.zenoh.get("tls", {}).get("mutual", False)):
        raise ConfigError(
            file,
            "zenoh.acl.enabled",
            "the ACL identifies peers by certificate: it needs tls.enabled and tls.mutual",
        )
    local = local_router_endpoint(endpoint, file, where)
    others = [e for h, e in dep.zenoh.get("routers", {}).items() if h != host]
    cfg: dict[str, Any] = {
        "mode": "router",
        "listen/endpoints": [endpoint] + ([local] if local != endpoint else []),
        "scouting/multicast/enabled": bool(dep.zenoh.get("multicast_scouting", False)),
        # Routers of other hosts: connect to them so the hosts form one network.
        "connect/endpoints": others if connect is None else list(connect),
    }
    if tls_on:
        cfg["transport/link/tls"] = tls_config(dep, ROUTER_NAME)
    if acl_on:
        cfg["access_control"] = acl_config(dep, host)
    return cfg


def open_router(cfg: dict[str, Any]):
    import zenoh

    conf = zenoh.Config()
    for path, value in cfg.items():
        conf.insert_json5(path, json.dumps(value))
    return zenoh.open(conf)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m deploy.router", description=__doc__.split("\n")[0])
    parser.add_argument("--config", default=str(SIM_DEPLOYMENT), help="deployment TOML")
    parser.add_argument("--host", required=True, help="host whose router this is")
    parser.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                        help="connect to this endpoint instead of the other hosts' routers the file names "
                             "(repeatable; 'none': connect to nothing, wait for the others)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname).1s %(name)s: %(message)s")
    dep = load_deployment(args.config)
    connect = None if args.connect is None else [e for e in args.connect if e != "none"]
    cfg = router_config(dep, args.host, connect)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    session = open_router(cfg)
    try:
        log.info(
            "router %s listening on %s (acl %s)",
            session.zid(),
            cfg["listen/endpoints"],
            "on" if "access_control" in cfg else "off",
        )
        notifier = Notifier()
        notifier.ready()  # systemd Type=notify / `biact up`: listening
        while not stop.wait(0.2):  # a timed wait: a signal that lands mid-call is never missed
            notifier.watchdog()
    finally:
        session.close()
    log.info("router stopped")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
