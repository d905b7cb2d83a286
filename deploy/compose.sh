#!/usr/bin/env bash
# Compose on the repository root's docker-compose.yml (project `metahrl`, from the root .env),
# with whichever Compose this host has: the v2 plugin (`docker compose`) when the docker CLI
# has it, else the standalone docker-compose (Debian bookworm ships 1.29 and no plugin). Both
# read the same files. `make docker-up`/`docker-down` run compose through this; so can you:
#   bash deploy/compose.sh ps
#   bash deploy/compose.sh up -d --no-recreate --scale actor=4 actor
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
if docker compose version >/dev/null 2>&1; then
  exec docker compose "$@"
elif command -v docker-compose >/dev/null 2>&1; then
  exec docker-compose "$@"
fi
echo "compose.sh: neither \`docker compose\` (the v2 plugin) nor docker-compose is installed (Debian: apt-get install docker-compose)" >&2
exit 127
