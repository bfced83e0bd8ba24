//! Connection quotas, per-address back-off on failed logins, and rate-limited logging.
//!
//! Every accepted connection holds one thread. Until it has authenticated (or, on a
//! server without a token, until its WebSocket handshake is done) it is *pending*:
//! pending connections have their own quota per client address and in all, and a
//! deadline from accept. Authenticated sessions have their own quota, so connections
//! that never authenticate cannot take the places of clients that do. Threads are capped
//! at `max_threads` (pending plus sessions). Refusals are decided in the accept thread,
//! before any thread is spawned.

use std::collections::HashMap;
use std::net::IpAddr;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Quotas and deadlines of a server (see the module docs).
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub struct Limits {
    /// Connection threads in all (pending connections plus sessions).
    pub max_threads: usize,
    /// Authenticated WebSocket sessions. Pending connections may use at most
    /// `max_threads - max_sessions` threads, so sessions always have room.
    pub max_sessions: usize,
    /// Pending connections (page requests included) per client address.
    pub max_pending_per_addr: usize,
    /// Time from accept to authenticated: the request head, the handshake and the `Auth`
    /// message must all arrive within it.
    pub login_deadline: Duration,
    /// Failed token attempts per address allowed before back-off starts.
    pub free_failures: u32,
    /// First back-off; it doubles with every further failure.
    pub backoff_base: Duration,
    /// Longest back-off.
    pub backoff_max: Duration,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_threads: 256,
            max_sessions: 64,
            // A browser opens up to 6 page connections and a WebSocket per host.
            max_pending_per_addr: 16,
            login_deadline: Duration::from_secs(5),
            free_failures: 3,
            backoff_base: Duration::from_secs(1),
            backoff_max: Duration::from_secs(60),
        }
    }
}

/// Why a connection was refused at accept.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum Refusal {
    /// Thread cap or pending quota reached: 503.
    Busy,
    /// The address is backing off after failed logins: 429, retry after this long.
    BackOff(Duration),
}

#[derive(Debug, Default)]
struct Failures {
    count: u32,
    until: Option<Instant>,
    last: Option<Instant>,
}

#[derive(Debug, Default)]
struct State {
    pending: usize,
    sessions: usize,
    peak_threads: usize,
    pending_by_addr: HashMap<IpAddr, usize>,
    failures: HashMap<IpAddr, Failures>,
}

/// Most addresses remembered for back-off; older entries are dropped past it.
const MAX_TRACKED_ADDRS: usize = 4096;

/// The admission state shared by the accept thread and every connection.
#[derive(Debug)]
pub struct Admission {
    limits: Limits,
    state: Mutex<State>,
}

/// Counts for [`Admission::snapshot`].
#[derive(Copy, Clone, Debug, Default, PartialEq, Eq)]
pub struct Occupancy {
    /// Connections not yet authenticated.
    pub pending: usize,
    /// Authenticated sessions.
    pub sessions: usize,
    /// Most threads held at once so far.
    pub peak_threads: usize,
}

/// A connection's place; gives it back on drop.
#[derive(Debug)]
pub struct Ticket {
    admission: Arc<Admission>,
    addr: IpAddr,
    session: bool,
}

impl Admission {
    /// Fresh state under `limits`.
    pub fn new(limits: Limits) -> Arc<Self> {
        Arc::new(Admission { limits, state: Mutex::new(State::default()) })
    }

    /// The limits.
    pub fn limits(&self) -> &Limits {
        &self.limits
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, State> {
        // Counters only: a panicking holder cannot leave them inconsistent.
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Admit a new connection from `addr` as pending, or say why not.
    pub fn enter(self: &Arc<Self>, addr: IpAddr, now: Instant) -> Result<Ticket, Refusal> {
        let l = &self.limits;
        let mut s = self.lock();
        if let Some(until) = s.failures.get(&addr).and_then(|f| f.until) {
            if until > now {
                return Err(Refusal::BackOff(until - now));
            }
        }
        let pending_cap = l.max_threads.saturating_sub(l.max_sessions);
        let here = s.pending_by_addr.get(&addr).copied().unwrap_or(0);
        if s.pending + s.sessions >= l.max_threads || s.pending >= pending_cap || here >= l.max_pending_per_addr {
            return Err(Refusal::Busy);
        }
        s.pending += 1;
        *s.pending_by_addr.entry(addr).or_insert(0) += 1;
        s.peak_threads = s.peak_threads.max(s.pending + s.sessions);
        Ok(Ticket { admission: self.clone(), addr, session: false })
    }

    /// Record a failed token attempt from `addr`; starts or extends its back-off.
    pub fn failed_login(&self, addr: IpAddr, now: Instant) {
        let l = self.limits;
        let mut s = self.lock();
        if s.failures.len() >= MAX_TRACKED_ADDRS && !s.failures.contains_key(&addr) {
            // Forget addresses whose back-off is long over, then the oldest.
            s.failures.retain(|_, f| f.last.is_some_and(|t| now.saturating_duration_since(t) < l.backoff_max));
            if s.failures.len() >= MAX_TRACKED_ADDRS {
                if let Some(oldest) = s.failures.iter().min_by_key(|(_, f)| f.last).map(|(a, _)| *a) {
                    s.failures.remove(&oldest);
                }
            }
        }
        let f = s.failures.entry(addr).or_default();
        // A long quiet spell forgives earlier failures.
        if f.last.is_some_and(|t| now.saturating_duration_since(t) > l.backoff_max * 4) {
            f.count = 0;
        }
        f.count = f.count.saturating_add(1);
        f.last = Some(now);
        if f.count > l.free_failures {
            let doublings = (f.count - l.free_failures - 1).min(16);
            let wait = l.backoff_base.saturating_mul(1 << doublings).min(l.backoff_max);
            f.until = Some(now + wait);
        }
    }

    /// A successful login from `addr` clears its failures.
    pub fn logged_in(&self, addr: IpAddr) {
        self.lock().failures.remove(&addr);
    }

    /// Current counts.
    pub fn snapshot(&self) -> Occupancy {
        let s = self.lock();
        Occupancy { pending: s.pending, sessions: s.sessions, peak_threads: s.peak_threads }
    }
}

impl Ticket {
    /// Turn this pending place into a session place; false (and still pending) when
    /// every session place is taken.
    pub fn promote(&mut self) -> bool {
        if self.session {
            return true;
        }
        let mut s = self.admission.lock();
        if s.sessions >= self.admission.limits.max_sessions {
            return false;
        }
        s.sessions += 1;
        release_pending(&mut s, self.addr);
        self.session = true;
        true
    }
}

fn release_pending(s: &mut State, addr: IpAddr) {
    s.pending -= 1;
    if let Some(n) = s.pending_by_addr.get_mut(&addr) {
        *n -= 1;
        if *n == 0 {
            s.pending_by_addr.remove(&addr);
        }
    }
}

impl Drop for Ticket {
    fn drop(&mut self) {
        let mut s = self.admission.lock();
        if self.session {
            s.sessions -= 1;
        } else {
            release_pending(&mut s, self.addr);
        }
    }
}

/// What [`QuietLog`] counts.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum Event {
    /// A connection that missed its login deadline or went silent.
    TimedOut,
    /// Refused at accept: quota or thread cap.
    RefusedBusy,
    /// Refused at accept: back-off after failed logins.
    RefusedBackOff,
    /// Wrong or missing token.
    LoginFailed,
    /// Closed for a protocol error, or failed with an I/O error.
    Error,
}

const EVENTS: usize = 5;
const EVENT_NAMES: [&str; EVENTS] =
    ["timed out", "refused (busy)", "refused (back-off)", "failed login", "closed on an error"];

/// Counts of connection events, logged as one summary line at most every `every` rather
/// than one line per connection (a flood of connections must not flood the log).
#[derive(Debug)]
pub struct QuietLog {
    every: Duration,
    state: Mutex<QuietState>,
}

#[derive(Debug, Default)]
struct QuietState {
    since_line: [u64; EVENTS],
    total: [u64; EVENTS],
    last_line: Option<Instant>,
    last_detail: String,
}

impl QuietLog {
    /// A log that writes at most one line per `every`.
    pub fn new(every: Duration) -> Self {
        QuietLog { every, state: Mutex::new(QuietState::default()) }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, QuietState> {
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Count an event; returns the summary line to write, if one is due.
    pub fn note(&self, event: Event, detail: &str, now: Instant) -> Option<String> {
        let mut s = self.lock();
        s.since_line[event as usize] += 1;
        s.total[event as usize] += 1;
        if !detail.is_empty() {
            s.last_detail = detail.chars().take(200).collect();
        }
        let due = s.last_line.is_none_or(|t| now.saturating_duration_since(t) >= self.every);
        due.then(|| {
            s.last_line = Some(now);
            Self::line(&mut s)
        })
    }

    /// The summary of events not yet written, if any (for shutdown).
    pub fn flush(&self) -> Option<String> {
        let mut s = self.lock();
        s.since_line.iter().any(|&n| n > 0).then(|| Self::line(&mut s))
    }

    fn line(s: &mut QuietState) -> String {
        let parts: Vec<String> = (0..EVENTS)
            .filter(|&i| s.since_line[i] > 0)
            .map(|i| format!("{} {}", s.since_line[i], EVENT_NAMES[i]))
            .collect();
        s.since_line = [0; EVENTS];
        let detail = std::mem::take(&mut s.last_detail);
        if detail.is_empty() {
            format!("connections: {}", parts.join(", "))
        } else {
            format!("connections: {} (last: {detail})", parts.join(", "))
        }
    }

    /// Events counted since start.
    pub fn total(&self, event: Event) -> u64 {
        self.lock().total[event as usize]
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn ip(n: u8) -> IpAddr {
        IpAddr::from([10, 0, 0, n])
    }

    #[test]
    fn pending_quota_per_address_and_sessions_apart() {
        let a =
            Admission::new(Limits { max_threads: 10, max_sessions: 4, max_pending_per_addr: 3, ..Limits::default() });
        let t0 = Instant::now();
        // One address cannot hold more than its quota of pending places...
        let mut held: Vec<Ticket> = (0..3).map(|_| a.enter(ip(1), t0).unwrap()).collect();
        assert_eq!(a.enter(ip(1), t0).unwrap_err(), Refusal::Busy);
        // ...and others still get in, up to the pending cap (threads - sessions = 6).
        held.extend((0..3).map(|_| a.enter(ip(2), t0).unwrap()));
        assert_eq!(a.enter(ip(3), t0).unwrap_err(), Refusal::Busy, "pending cap reached");
        // Sessions have their own places: a pending connection that authenticates moves
        // there, freeing its pending place.
        assert!(held[0].promote());
        let extra = a.enter(ip(3), t0).unwrap();
        assert_eq!(a.snapshot(), Occupancy { pending: 6, sessions: 1, peak_threads: 7 });
        for t in held.iter_mut().skip(1).take(3) {
            assert!(t.promote());
        }
        assert!(!held[4].promote(), "all 4 session places taken");
        drop(extra);
        drop(held);
        assert_eq!(a.snapshot(), Occupancy { pending: 0, sessions: 0, peak_threads: 7 });
    }

    #[test]
    fn failed_logins_back_off_per_address_and_success_clears() {
        let l = Limits {
            free_failures: 1,
            backoff_base: Duration::from_secs(1),
            backoff_max: Duration::from_secs(8),
            ..Limits::default()
        };
        let a = Admission::new(l);
        let t0 = Instant::now();
        a.failed_login(ip(1), t0);
        assert!(a.enter(ip(1), t0).is_ok(), "the first failure is free");
        a.failed_login(ip(1), t0);
        assert_eq!(a.enter(ip(1), t0).unwrap_err(), Refusal::BackOff(Duration::from_secs(1)));
        assert!(a.enter(ip(2), t0).is_ok(), "other addresses unaffected");
        assert!(a.enter(ip(1), t0 + Duration::from_secs(1)).is_ok(), "back-off over");
        let mut wait = Vec::new();
        for k in 0..6 {
            let t = t0 + Duration::from_secs(2 + k);
            a.failed_login(ip(1), t);
            match a.enter(ip(1), t) {
                Err(Refusal::BackOff(d)) => wait.push(d.as_secs()),
                other => panic!("{other:?}"),
            }
        }
        assert_eq!(wait, [2, 4, 8, 8, 8, 8], "doubles up to the maximum");
        a.logged_in(ip(1));
        assert!(a.enter(ip(1), t0 + Duration::from_secs(8)).is_ok(), "a success clears the failures");
    }

    #[test]
    fn tracked_addresses_stay_bounded() {
        let a = Admission::new(Limits::default());
        let t0 = Instant::now();
        for i in 0..(MAX_TRACKED_ADDRS as u32 + 500) {
            a.failed_login(IpAddr::from(i.to_be_bytes()), t0 + Duration::from_millis(i as u64));
        }
        assert!(a.lock().failures.len() <= MAX_TRACKED_ADDRS);
    }

    #[test]
    fn a_flood_of_events_writes_one_line_per_interval() {
        let log = QuietLog::new(Duration::from_secs(10));
        let t0 = Instant::now();
        let lines: Vec<String> =
            (0..5000).filter_map(|i| log.note(Event::TimedOut, "", t0 + Duration::from_millis(i))).collect();
        // 5 s of events: the first writes a line, the rest wait for the next interval.
        assert_eq!(lines, ["connections: 1 timed out"]);
        let next = log.note(Event::LoginFailed, "wrong token", t0 + Duration::from_secs(10)).unwrap();
        assert_eq!(next, "connections: 4999 timed out, 1 failed login (last: wrong token)");
        assert_eq!(log.flush(), None);
        log.note(Event::RefusedBusy, "", t0 + Duration::from_secs(11));
        assert_eq!(log.flush().unwrap(), "connections: 1 refused (busy)");
        assert_eq!(log.total(Event::TimedOut), 5000);
    }
}
