#!/usr/bin/env bash
# A real one-node SLURM (Debian's 22.05) on this machine, for tests of the SLURM path.
#
#   slurm/local_cluster.sh start    install when missing, munge key, slurm.conf, start munged/slurmctld/slurmd
#   slurm/local_cluster.sh stop     stop the daemons this script started (by their pid files)
#   slurm/local_cluster.sh status   print daemon pids and `sinfo`
#
# Idempotent: `start` on a running cluster only checks it; `stop` on a stopped one does nothing.
# Needs root (apt-get, /etc/slurm, /run). It refuses to overwrite a slurm.conf that it did not write,
# so it never clobbers a real cluster's configuration.
set -euo pipefail

MARK="# written by anchoralign slurm/local_cluster.sh"
CONF=/etc/slurm/slurm.conf
RUN=/run/anchoralign-slurm
CTLD_PID=$RUN/slurmctld.pid
SLURMD_PID=$RUN/slurmd.pid
MUNGE_PID=/run/munge/munged.pid
LOG=/var/log/slurm
PARTITION=${SLURM_LOCAL_PARTITION:-debug}

die() { echo "local_cluster.sh: $*" >&2; exit 1; }

alive() {  # alive PIDFILE -> 0 when the pid in it runs
  [[ -s "$1" ]] && kill -0 "$(cat "$1")" 2>/dev/null
}

need_root() {
  [[ $(id -u) == 0 ]] || die "must run as root (it installs packages and writes /etc/slurm); try: sudo $0 $*"
}

install_packages() {
  local missing=()
  for bin in /usr/sbin/slurmctld /usr/sbin/slurmd /usr/bin/sbatch /usr/sbin/munged; do
    [[ -x $bin ]] || missing+=("$bin")
  done
  ((${#missing[@]} == 0)) && return 0
  echo "installing SLURM and munge (missing: ${missing[*]})"
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq || die "apt-get update failed: no package registry reachable"
  apt-get install -y -qq slurmctld slurmd slurm-client munge >/dev/null \
    || die "apt-get install slurmctld slurmd slurm-client munge failed"
}

start_munge() {
  if alive "$MUNGE_PID"; then return 0; fi
  if [[ ! -s /etc/munge/munge.key ]]; then
    mkdir -p /etc/munge
    head -c 1024 /dev/urandom >/etc/munge/munge.key
  fi
  chown munge:munge /etc/munge/munge.key && chmod 0400 /etc/munge/munge.key
  mkdir -p /run/munge /var/log/munge /var/lib/munge
  chown munge:munge /run/munge /var/log/munge /var/lib/munge
  chmod 0755 /run/munge
  rm -f /run/munge/munge.socket.2.lock
  su -s /bin/sh munge -c "/usr/sbin/munged --pid-file=$MUNGE_PID" || die "munged did not start (see /var/log/munge/munged.log)"
  for _ in $(seq 50); do munge -n 2>/dev/null | unmunge >/dev/null 2>&1 && return 0; sleep 0.1; done
  die "munge -n | unmunge does not succeed: check /var/log/munge/munged.log"
}

write_conf() {
  if [[ -e $CONF ]] && ! head -1 "$CONF" | grep -qF "$MARK"; then
    die "$CONF exists and was not written by this script; refusing to overwrite it (move it away to use the local cluster)"
  fi
  local host cpus mem_mb
  host=$(hostname -s)
  # nproc honours OMP_NUM_THREADS (a shell with OMP_NUM_THREADS=1 would give a 1-CPU node that can
  # never start the 2-task DDP job); the node has what the process may run on
  cpus=$(env -u OMP_NUM_THREADS -u OMP_THREAD_LIMIT nproc)
  # slurmd drains a node that claims more memory than it has: leave 1 GiB to the system.
  mem_mb=$(($(awk '/^MemTotal:/ {print $2}' /proc/meminfo) / 1024 - 1024))
  mkdir -p /etc/slurm /var/spool/slurmctld /var/spool/slurmd "$LOG" "$RUN"
  cat >"$CONF.tmp" <<EOF
$MARK
ClusterName=anchoralign
SlurmctldHost=$host
SlurmUser=root
AuthType=auth/munge
StateSaveLocation=/var/spool/slurmctld
SlurmdSpoolDir=/var/spool/slurmd
SlurmctldPidFile=$CTLD_PID
SlurmdPidFile=$SLURMD_PID
SlurmctldLogFile=$LOG/slurmctld.log
SlurmdLogFile=$LOG/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
MpiDefault=none
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
ReturnToService=2
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobRequeue=1
# Short grace between SIGTERM and SIGKILL so that a requeue (preemption) takes seconds, not 30 s.
KillWait=5
MinJobAge=300
NodeName=$host CPUs=$cpus RealMemory=$mem_mb State=UNKNOWN
PartitionName=$PARTITION Nodes=$host Default=YES MaxTime=INFINITE State=UP
EOF
  mv "$CONF.tmp" "$CONF"
}

wait_idle() {
  local host state
  host=$(hostname -s)
  for _ in $(seq 60); do
    state=$(sinfo -h -n "$host" -o %T 2>/dev/null || true)
    case $state in
      idle* | mixed* | allocated*) return 0 ;;
      drain* | down*) scontrol update NodeName="$host" State=RESUME >/dev/null 2>&1 || true ;;
    esac
    sleep 0.5
  done
  die "node $host is not idle after 30 s (state '${state:-none}'); see $LOG/slurmctld.log and $LOG/slurmd.log"
}

start() {
  need_root start
  install_packages
  start_munge
  if alive "$CTLD_PID" && alive "$SLURMD_PID"; then
    wait_idle
    echo "local SLURM already running (slurmctld $(cat "$CTLD_PID"), slurmd $(cat "$SLURMD_PID"))"
    return 0
  fi
  write_conf
  if ! alive "$CTLD_PID"; then
    /usr/sbin/slurmctld -f "$CONF" || die "slurmctld did not start; see $LOG/slurmctld.log"
  fi
  for _ in $(seq 50); do scontrol ping 2>/dev/null | grep -q UP && break; sleep 0.2; done
  if ! alive "$SLURMD_PID"; then
    /usr/sbin/slurmd -f "$CONF" || die "slurmd did not start; see $LOG/slurmd.log"
  fi
  for _ in $(seq 50); do alive "$CTLD_PID" && alive "$SLURMD_PID" && break; sleep 0.2; done
  alive "$CTLD_PID" || die "slurmctld exited; see $LOG/slurmctld.log"
  alive "$SLURMD_PID" || die "slurmd exited; see $LOG/slurmd.log"
  wait_idle
  echo "local SLURM up: partition $PARTITION on $(hostname -s) ($(env -u OMP_NUM_THREADS -u OMP_THREAD_LIMIT nproc) CPUs); slurmctld $(cat "$CTLD_PID"), slurmd $(cat "$SLURMD_PID")"
}

stop_pid() {  # stop_pid NAME PIDFILE
  alive "$2" || { rm -f "$2"; return 0; }
  local pid
  pid=$(cat "$2")
  kill "$pid"
  for _ in $(seq 50); do kill -0 "$pid" 2>/dev/null || break; sleep 0.1; done
  if kill -0 "$pid" 2>/dev/null; then kill -9 "$pid"; fi
  rm -f "$2"
  echo "stopped $1 ($pid)"
}

stop() {
  need_root stop
  # Jobs still running would be killed with slurmd anyway; cancel them so their state is not kept.
  if alive "$CTLD_PID"; then scancel --quiet --user=root 2>/dev/null || true; fi
  stop_pid slurmd "$SLURMD_PID"
  stop_pid slurmctld "$CTLD_PID"
  if [[ ${KEEP_MUNGE:-0} != 1 ]]; then stop_pid munged "$MUNGE_PID"; fi
}

status() {
  for f in "$MUNGE_PID" "$CTLD_PID" "$SLURMD_PID"; do
    if alive "$f"; then echo "$(basename "$f" .pid): running ($(cat "$f"))"; else echo "$(basename "$f" .pid): stopped"; fi
  done
  if alive "$CTLD_PID"; then sinfo; fi
}

case ${1:-} in
  start) start ;;
  stop) stop ;;
  status) status ;;
  *) echo "usage: $0 start|stop|status" >&2; exit 2 ;;
esac
