#!/bin/sh
# The container's role switch (deploy/container/Containerfile): `persephone-entrypoint ROLE [options]`
# runs the same command as deploy/systemd/persephone-ROLE.service, from the same variables
# (PERSEPHONE_MISSION, PERSEPHONE_ENDPOINT, ...; docs/deploy.md), with the state in
# /var/lib/persephone/ROLE (a volume). Options after ROLE go last. The process replaces this
# shell (exec): it gets the container's SIGTERM and its exit code is the container's.
set -eu
python=${PERSEPHONE_PYTHON:-python}
zenoh=${PERSEPHONE_ZENOH_DIR:-/opt/persephone/deploy/zenoh}
state=${PERSEPHONE_STATE:-/var/lib/persephone}
# An env file written for systemd quotes its multi-word values; `docker run --env-file` keeps
# the quotes: drop them.
unquote() { v=$1; v=${v#\"}; v=${v%\"}; printf '%s' "$v"; }
need() { eval "v=\${$1:-}"; [ -n "$v" ] || { echo "persephone-entrypoint: $role needs $1 (docs/deploy.md)" >&2; exit 2; }; }
role=${1:-}
[ $# -gt 0 ] && shift
security=$(unquote "${PERSEPHONE_SECURITY:-}")
args=$(unquote "${PERSEPHONE_ARGS:-}")
# Unset (not empty: a config that names its own Zenoh file): the image's committed files.
case "$role" in
explorer)
  need PERSEPHONE_MISSION; need PERSEPHONE_ENDPOINT; need PERSEPHONE_INPUT
  zenoh_args=$(unquote "${PERSEPHONE_ZENOH-"--set nodes.zenoh_config=$zenoh/explorer.json5"}")
  # shellcheck disable=SC2086 # $security, $zenoh_args and $args are lists of words, as in the unit
  exec "$python" -m explorer serve --input "$PERSEPHONE_INPUT" --rate "${PERSEPHONE_RATE:-1.0}" \
    --endpoint "$PERSEPHONE_ENDPOINT" --state "$state/explorer" --mission "$PERSEPHONE_MISSION" \
    ${PERSEPHONE_CONFIG:+--config "$PERSEPHONE_CONFIG"} $security $zenoh_args $args \
    --timeout "${PERSEPHONE_TIMEOUT_S:-2592000.0}" "$@" ;;
relay)
  need PERSEPHONE_MISSION; need PERSEPHONE_UPSTREAM; need PERSEPHONE_LISTEN; need PERSEPHONE_EXPLORER_KEY
  # shellcheck disable=SC2086
  exec "$python" -m explorer relay --upstream "$PERSEPHONE_UPSTREAM" --listen "$PERSEPHONE_LISTEN" \
    --store "$state/relay" --mission "$PERSEPHONE_MISSION" --id "${PERSEPHONE_ID:-relay-1}" \
    --explorer-key "$PERSEPHONE_EXPLORER_KEY" $security $args "$@" ;;
inspector)
  need PERSEPHONE_MISSION; need PERSEPHONE_CONNECT
  zenoh_args=$(unquote "${PERSEPHONE_ZENOH-"--zenoh-config $zenoh/inspector.json5"}")
  # shellcheck disable=SC2086
  exec "$python" -m inspector_stub listen --connect "$PERSEPHONE_CONNECT" --mission "$PERSEPHONE_MISSION" \
    --out "$state/inspector" --id "${PERSEPHONE_ID:-inspector-1}" $zenoh_args $security \
    ${PERSEPHONE_CONFIG:+--config "$PERSEPHONE_CONFIG"} $args "$@" ;;
*)
  echo "usage: persephone-entrypoint explorer|relay|inspector [options] (docs/deploy.md)" >&2
  [ "$role" = "--help" ] || [ "$role" = "-h" ]
  exit $? ;;
esac
