"""The pose source on Zenoh (transport "zenoh", bus_adapters/transports.py): the rig publishes the
camera, gyro, global-camera and ground-truth samples as CDR-encoded ROS 2 messages under
hil.zenoh_prefix (bus_adapters/zenoh_topics.py), the bridge's PoseInbox takes them and publishes the
controller's status. Sessions are loopback peers authenticated with credentials derived from the rig
key unless --zenoh-router or --zenoh-config say otherwise.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from bus_adapters.transports import BRIDGE, RigFacts, SetupError

# zenoh, rosbags and the inbox load when a side opens (configure, open_*), not for --help
BRIDGE_PORTS = ("zenoh_bridge_port", "zenoh_emulator_port")  # the bridge's own port and its peer's; the rig's reversed


def add_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--zenoh-config", type=Path, help="Zenoh config file (JSON5); default: loopback peer mode")
    parser.add_argument("--zenoh-router", help="connect as a client to this Zenoh router (e.g. tcp/127.0.0.1:7447)")


def configure(options: argparse.Namespace, hil: dict, role: str, log=print):
    """A zenoh.Config: --zenoh-config FILE (taken as it is), else --zenoh-router ENDPOINT (client
    mode), else loopback peer mode; the last two authenticate with credentials derived from the rig key."""
    from bus_adapters import zenoh_topics as zt
    from bus_adapters.can_link import default_key_path, load_or_create_key

    try:
        if options.zenoh_config is not None:
            config = zt.load_config(options.zenoh_config, None)
            if not zt.check_credentials(config, options.zenoh_config):
                log(f"warning: {options.zenoh_config} sets no Zenoh authentication: any process that reaches "
                    "these endpoints can publish on the rig's keys")
            return config
        own, peer = BRIDGE_PORTS if role == BRIDGE else BRIDGE_PORTS[::-1]
        user = zt.BRIDGE_USER if role == BRIDGE else zt.RIG_USER
        key_path = options.can_key or default_key_path()
        auth = zt.rig_auth(load_or_create_key(key_path, create=user == zt.RIG_USER), user, key_path.parent,
                           ros_gateway=hil["ros2"] != "off")
        if options.zenoh_router:
            return zt.router_config(options.zenoh_router, hil[own], auth)
        return zt.loopback_config(hil[own], (hil[peer],), auth=auth, prefix=hil["zenoh_prefix"],
                                  gateway_inputs=hil["ros2_gateway_inputs"])
    except ValueError as exc:
        raise SetupError(str(exc)) from exc


def _session(config, rig: RigFacts):
    from bus_adapters import zenoh_topics as zt

    session = zt.open_session(config)
    rig.stack.callback(session.close)
    return session


def open_bridge(config, rig: RigFacts):
    """The bridge's PoseInbox (bus_adapters/bridge_io.py) on the rig's keys."""
    from bus_adapters import zenoh_topics as zt
    from bus_adapters.bridge_io import PoseInbox

    keys = zt.keys_of(rig.hil)
    inbox = PoseInbox(_session(config, rig), keys, max_age_s=rig.hil["stale_pose_s"], rate_limits=_rate_limits(rig, keys),
                      max_sample_bytes=rig.hil["max_sample_bytes"], expect_twist=rig.camera_measures_twist,
                      traffic=rig.traffic, require_attachment=rig.hil["ros2_require_attachment"],
                      step_topics=rig.hil["ros2"] != "off")
    rig.stack.callback(inbox.close)
    return inbox


def _rate_limits(rig: RigFacts, keys) -> dict[str, float]:
    """Twice the rate each rig key is published at: anything faster is a flood and is dropped."""
    camera, glob, tick = (rig.sensor_rates_hz[k] for k in ("camera", "global_camera", "tick"))
    return {keys.marker_pose: 2 * camera, keys.marker_twist: 2 * camera, keys.empty_frame: 2 * camera,
            keys.imu: 2 * tick, keys.global_pose: 2 * glob, keys.truth: 100.0}


def open_rig(config, rig: RigFacts):
    """The rig's cameras, gyro and truth publishers (bus_adapters/zenoh_topics.py RigPublishers)."""
    from bus_adapters import zenoh_topics as zt

    return zt.RigPublishers(_session(config, rig), zt.keys_of(rig.hil), rig.stack)
