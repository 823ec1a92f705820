# The ladder's rungs (docs/environments.md): how long the cue stays
# visible. Sourced by scripts/shell-game.sh and scripts/shell-game-64.sh.
#
# rung_env_config RUNG: the shell-game environment config of RUNG (L0–L5;
# L0 is the real task's environment on a handful of episodes).
rung_env_config() {
  case "$1" in
    L0 | L5) echo '{}' ;;
    L1) echo '{"cue_steps": 36}' ;;
    L2) echo '{"cue_steps": 13}' ;;
    L3) echo '{"cue_steps": 10}' ;;
    L4) echo '{"cue_steps": 6}' ;;
    *) echo "RUNG must be one of L0..L5, not $1" >&2; return 2 ;;
  esac
}
