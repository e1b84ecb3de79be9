#!/usr/bin/env bash
# Start a single-node SLURM cluster on this machine (for the cluster tests; see tests/slurm.py).
#
# Idempotent: installs slurmctld/slurmd/slurm-client/munge with apt when missing, writes a munge key
# when absent, starts munged, writes /etc/slurm/slurm.conf for ONE node (this host, its CPUs and
# memory read now), starts slurmctld and slurmd directly (no systemd), waits until the node is idle
# and prints one summary line. Running it again when everything is up only re-checks (nothing is
# restarted, queued jobs stay). slurmctld always starts with a clean job state: a new session or CI
# run gets an empty queue. A changed configuration (other host, CPUs, memory, settings below)
# restarts both daemons.
#
# Exit codes: 0 up; 2 packages could not be installed; 3 a daemon did not come up (log tails printed).
# Environment: KBR_SLURM_CPUS (default: nproc) - CPUs to advertise (may exceed the real count: slurmd
#              runs with config_overrides); KBR_SLURM_WAIT_S (default 60) - bound on each wait.
set -uo pipefail

log() { echo "start_slurm: $*" >&2; }
die() { local rc=$1; shift; log "ERROR: $*"; exit "$rc"; }

[ "$(id -u)" = 0 ] || die 2 "must run as root (installs packages and starts system daemons)"

t0=$(date +%s.%N)
WAIT_S=${KBR_SLURM_WAIT_S:-60}
CONF_DIR=/etc/slurm
CONF=$CONF_DIR/slurm.conf
LOG_DIR=/var/log/slurm
CTLD_STATE=/var/spool/slurmctld
SLURMD_SPOOL=/var/spool/slurmd
PKGS=(slurmctld slurmd slurm-client munge)

# ---------------------------------------------------------------- packages
missing_pkgs() {
  local p
  for p in "${PKGS[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q '^install ok installed$' || echo "$p"
  done
}

apt_install() {   # $@ packages; prints apt's output to a log file
  # A policy-rc.d exiting 101 keeps the packages' init scripts from starting daemons before the
  # configuration exists (the image ships one; add a temporary one otherwise).
  local own_policy=0 rc
  if [ ! -e /usr/sbin/policy-rc.d ]; then
    printf '#!/bin/sh\nexit 101\n' > /usr/sbin/policy-rc.d && chmod 755 /usr/sbin/policy-rc.d && own_policy=1
  fi
  DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends \
    -o Dpkg::Options::=--force-confdef -o Dpkg::Options::=--force-confold "$@" >>"$APT_LOG" 2>&1
  rc=$?
  [ "$own_policy" = 1 ] && rm -f /usr/sbin/policy-rc.d
  return $rc
}

mapfile -t missing < <(missing_pkgs)
if [ "${#missing[@]}" -gt 0 ]; then
  command -v apt-get >/dev/null || die 2 "packages missing (${missing[*]}) and apt-get is not available"
  APT_LOG=$(mktemp /tmp/start_slurm_apt.XXXXXX.log)
  log "installing ${missing[*]} (apt log: $APT_LOG)"
  # Try the package lists already on the machine first; refresh them only if that fails
  # (no list yet, or the listed versions are gone from the mirror).
  if ! apt_install "${missing[@]}"; then
    log "install from the current package lists failed; running apt-get update"
    if ! DEBIAN_FRONTEND=noninteractive apt-get update -q >>"$APT_LOG" 2>&1 || ! apt_install "${missing[@]}"; then
      tail -n 15 "$APT_LOG" >&2
      why=$(grep -E '^(E|W): ' "$APT_LOG" | tail -n 1)
      die 2 "cannot install the SLURM packages (${missing[*]}): ${why:-apt-get failed} (log: $APT_LOG)"
    fi
  fi
  mapfile -t missing < <(missing_pkgs)
  [ "${#missing[@]}" -eq 0 ] || die 2 "packages still not installed after apt-get: ${missing[*]}"
fi
for b in munged munge unmunge slurmctld slurmd sinfo scontrol sbatch; do
  command -v "$b" >/dev/null || die 2 "$b not found after installing ${PKGS[*]}"
done

# ---------------------------------------------------------------- host name
NODE=$(hostname -s)
[ -n "$NODE" ] || die 3 "empty host name"
if ! getent hosts "$NODE" >/dev/null; then
  log "adding '$NODE' to /etc/hosts"
  echo "127.0.0.1 $NODE" >> /etc/hosts
fi

# ---------------------------------------------------------------- munge
munge_ok() { munge -n 2>/dev/null | unmunge >/dev/null 2>&1; }
getent passwd munge >/dev/null || die 2 "user 'munge' missing (the munge package creates it)"
install -d -o munge -g munge -m 0700 /etc/munge /var/lib/munge /var/log/munge
install -d -o munge -g munge -m 0755 /run/munge
if [ ! -s /etc/munge/munge.key ]; then
  log "writing a munge key"
  if command -v mungekey >/dev/null; then
    mungekey --create --keyfile=/etc/munge/munge.key --force >/dev/null 2>&1 \
      || dd if=/dev/urandom of=/etc/munge/munge.key bs=1024 count=1 status=none
  else
    dd if=/dev/urandom of=/etc/munge/munge.key bs=1024 count=1 status=none
  fi
fi
chown munge:munge /etc/munge/munge.key && chmod 0400 /etc/munge/munge.key
if ! munge_ok; then
  # a stale socket/pid from a killed munged makes the new one refuse to start
  if ! pgrep -x munged >/dev/null; then rm -f /run/munge/munge.socket.2 /run/munge/munge.socket.2.lock /run/munge/munged.pid; fi
  if ! pgrep -x munged >/dev/null; then
    runuser -u munge -- munged || die 3 "munged failed to start: $(tail -n 5 /var/log/munge/munged.log 2>/dev/null)"
  fi
  for _ in $(seq 1 50); do munge_ok && break; sleep 0.1; done
  munge_ok || die 3 "munge does not answer: $(tail -n 5 /var/log/munge/munged.log 2>/dev/null)"
fi

# ---------------------------------------------------------------- slurm.conf
CPUS=${KBR_SLURM_CPUS:-$(nproc)}
[[ "$CPUS" =~ ^[1-9][0-9]*$ ]] || die 3 "KBR_SLURM_CPUS must be a positive integer, not '$CPUS'"
mem_total_mib=$(awk '/^MemTotal:/ {print int($2/1024)}' /proc/meminfo)
slurmd_mem=$(slurmd -C 2>/dev/null | sed -n 's/.*RealMemory=\([0-9]*\).*/\1/p' | head -n 1)
if [ -n "$slurmd_mem" ] && [ "$slurmd_mem" -lt "$mem_total_mib" ]; then mem_total_mib=$slurmd_mem; fi
headroom=$(( mem_total_mib / 10 )); [ "$headroom" -lt 1024 ] && headroom=1024
REAL_MEM=$(( mem_total_mib - headroom ))
[ "$REAL_MEM" -gt 256 ] || REAL_MEM=256

mkdir -p "$CONF_DIR" "$LOG_DIR" "$CTLD_STATE" "$SLURMD_SPOOL"
new_conf=$(mktemp /tmp/slurm.conf.XXXXXX)
cat > "$new_conf" <<CONF
# Written by scripts/slurm/start_slurm.sh: a single-node test cluster ($NODE). Rewritten when
# the host, CPUs or memory change; edit the script, not this file.
ClusterName=kbr
SlurmctldHost=$NODE(127.0.0.1)
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
CredType=cred/munge
# cred_expire also sets how long a requeued job waits before it may start again (default 120 s)
AuthInfo=cred_expire=10
StateSaveLocation=$CTLD_STATE
SlurmdSpoolDir=$SLURMD_SPOOL
SlurmctldPidFile=/run/slurmctld.pid
SlurmdPidFile=/run/slurmd.pid
SlurmctldLogFile=$LOG_DIR/slurmctld.log
SlurmdLogFile=$LOG_DIR/slurmd.log
SlurmctldDebug=info
SlurmdDebug=info
# no cgroups (the sandbox may not allow them), no accounting database
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
MpiDefault=none
SwitchType=switch/none
MailProg=/bin/true
# scheduling: cores and memory are the consumable resources; react within about a second
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
SchedulerParameters=batch_sched_delay=0,sched_interval=1,sched_min_interval=0,bf_interval=1
DefMemPerCPU=512
# quick timeouts and kills for tests; finished jobs stay visible to scontrol for MinJobAge seconds
JobRequeue=1
ReturnToService=2
SlurmctldTimeout=30
SlurmdTimeout=30
MessageTimeout=10
InactiveLimit=0
KillWait=5
OverTimeLimit=0
MinJobAge=300
Waittime=0
SlurmdParameters=config_overrides
NodeName=$NODE NodeAddr=127.0.0.1 NodeHostname=$NODE CPUs=$CPUS Boards=1 SocketsPerBoard=1 CoresPerSocket=$CPUS ThreadsPerCore=1 RealMemory=$REAL_MEM State=UNKNOWN
PartitionName=debug Nodes=$NODE Default=YES MaxTime=INFINITE State=UP OverSubscribe=NO
# The partition names the docs' commands use (hydra.launcher.partition=gpu, --partition=cpu), so that
# they run here as typed; all three share the one node.
PartitionName=gpu Nodes=$NODE MaxTime=INFINITE State=UP OverSubscribe=NO
PartitionName=cpu Nodes=$NODE MaxTime=INFINITE State=UP OverSubscribe=NO
CONF

pid_alive() { [ -s "$1" ] && kill -0 "$(cat "$1")" 2>/dev/null; }
stop_daemon() {   # $1 name, $2 pidfile
  local pid
  pid_alive "$2" || return 0
  pid=$(cat "$2")
  kill "$pid" 2>/dev/null
  for _ in $(seq 1 100); do kill -0 "$pid" 2>/dev/null || return 0; sleep 0.1; done
  log "$1 ($pid) did not stop on SIGTERM; killing it"
  kill -9 "$pid" 2>/dev/null
  sleep 0.5
}

if ! cmp -s "$new_conf" "$CONF"; then
  [ -e "$CONF" ] && log "configuration changed: restarting the daemons with a clean state"
  stop_daemon slurmd /run/slurmd.pid
  stop_daemon slurmctld /run/slurmctld.pid
  install -m 0644 "$new_conf" "$CONF"
fi
rm -f "$new_conf"

# ---------------------------------------------------------------- daemons
tails() {
  local f
  for f in "$LOG_DIR/slurmctld.log" "$LOG_DIR/slurmd.log"; do
    [ -e "$f" ] && { echo "----- tail $f" >&2; tail -n 20 "$f" >&2; }
  done
}

if ! pid_alive /run/slurmctld.pid; then
  # A controller that is not running starts with a clean state (-c): jobs left from an earlier
  # session would otherwise be requeued (JobRequeue=1) and hold the cores the tests need.
  slurmctld -f "$CONF" -c -i || { tails; die 3 "slurmctld failed to start"; }
fi
ctld_up=0
for _ in $(seq 1 $(( WAIT_S * 5 ))); do
  if scontrol ping 2>/dev/null | grep -q 'is UP'; then ctld_up=1; break; fi
  sleep 0.2
done
[ "$ctld_up" = 1 ] || { tails; die 3 "slurmctld does not answer after ${WAIT_S}s"; }

if ! pid_alive /run/slurmd.pid; then
  slurmd -f "$CONF" || { tails; die 3 "slurmd failed to start"; }
fi

node_state() { sinfo -h -N -n "$NODE" -o '%T' 2>/dev/null | head -n 1; }
resumed=0
state=""
for _ in $(seq 1 $(( WAIT_S * 5 ))); do
  state=$(node_state)
  case "$state" in
    idle|mixed|allocated|completing) break ;;
    down*|drain*|fail*)
      if [ "$resumed" = 0 ]; then
        log "node $NODE is $state ($(scontrol show node "$NODE" | sed -n 's/.*Reason=//p')); resuming it"
        scontrol update NodeName="$NODE" State=RESUME >/dev/null 2>&1
        resumed=1
      fi ;;
  esac
  sleep 0.2
done
case "$state" in
  idle|mixed|allocated|completing) ;;
  *) tails; scontrol show node "$NODE" >&2 2>/dev/null
     die 3 "node $NODE is '${state:-not listed}' after ${WAIT_S}s (expected idle)" ;;
esac

t1=$(date +%s.%N)
echo "SLURM $(sinfo -V | awk '{print $2}') up: node $NODE state=$state CPUs=$CPUS RealMemory=${REAL_MEM}MiB partitions=debug,gpu,cpu (conf $CONF, logs $LOG_DIR) in $(awk -v a="$t0" -v b="$t1" 'BEGIN{printf "%.1f", b-a}')s"
