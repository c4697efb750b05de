# Zenoh session config for a routed network: this process is a *client* of a zenohd router.
# Use it with any any6d command that talks Zenoh:  -c config/router.yaml
#
# One machine:     run `zenohd -l tcp/127.0.0.1:7447` (or rmw_zenohd) and keep the endpoint below.
# Several robots:  run zenohd on a machine every robot can reach and put its address below,
#                  e.g. tcp/192.168.1.10:7447; add more endpoints for redundant routers.
# The router does discovery and forwarding; the distribution logic is Zenoh's, not any6d's.
# Flags still win over this file: -e tcp/10.0.0.5:7447 replaces the endpoints listed here.
mode: client
connect:
  endpoints:
    - tcp/127.0.0.1:7447
  # At start, wait up to 3 s for a router, then fail with a clear error. Once connected, the
  # session reconnects on its own when the router restarts; publishing never waits for it.
  timeout_ms: 3000
scouting:
  multicast:
    enabled: false   # no discovery packets on the LAN; the router is named explicitly
