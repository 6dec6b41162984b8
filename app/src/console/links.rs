//! The console's view of each bridge: link up and down, the round trip and
//! the clock offset, for the event log, the hold on a lost link and the
//! report.

use foresight_runtime::bus::{topic, Bus, Subscriber};
use foresight_runtime::msg::{BridgeStatus, Mode};
use foresight_runtime::stats::LatencySamples;

use super::Console;
use crate::report::BridgeReport;

pub struct LinkWatch {
    pub name: String,
    statuses: Subscriber<BridgeStatus>,
    downs: u32,
    latest: Option<BridgeStatus>,
    round_trips_us: LatencySamples,
    /// A command arrived since policy mode began: from now on, silence means a hung policy.
    heard: bool,
    /// Policy mode with the link up and no command yet: since when (status
    /// time, ns). Only on the link the setup's remote policy is behind.
    unheard_since_ns: Option<u64>,
    behind_policy: bool,
    quiet_timeout_ms: f64,
}

/// How long a remote policy may take for its first command after policy
/// mode began (its first inference may warm up), as a multiple of the quiet
/// timeout and at least 10 s.
fn first_command_timeout_ms(quiet_timeout_ms: f64) -> f64 {
    (5.0 * quiet_timeout_ms).max(10_000.0)
}

/// What changed on a link since the last poll.
enum News {
    Up(BridgeStatus),
    Down(BridgeStatus),
    Refused(BridgeStatus),
    /// Policy mode, link up, and no command for `quiet_timeout_ms` (or none
    /// at all since policy mode began, for the first command's timeout): for how long, ms.
    Quiet(BridgeStatus, f64),
}

impl LinkWatch {
    pub fn new(bus: &Bus, name: &str, quiet_timeout_ms: f64, behind_policy: bool) -> anyhow::Result<Self> {
        Ok(LinkWatch {
            name: name.to_string(),
            heard: false,
            unheard_since_ns: None,
            behind_policy,
            quiet_timeout_ms,
            statuses: bus.subscriber(&topic::bridge_status(name))?,
            downs: 0,
            latest: None,
            round_trips_us: LatencySamples::default(),
        })
    }

    fn poll(&mut self, policy_mode: bool) -> anyhow::Result<Vec<News>> {
        let mut news = Vec::new();
        while let Some(s) = self.statuses.try_recv()? {
            // Status comes ten times a second: a command within two periods is "just now".
            self.heard = policy_mode && (self.heard || s.quiet_ms < 200);
            if self.heard && s.up != 0 && f64::from(s.quiet_ms) > self.quiet_timeout_ms {
                self.heard = false;
                news.push(News::Quiet(s, f64::from(s.quiet_ms)));
            }
            // A policy that never sends its first command would leave a lockstep sim waiting in silence.
            let waiting = self.behind_policy && policy_mode && s.up != 0 && !self.heard;
            self.unheard_since_ns = waiting.then(|| self.unheard_since_ns.unwrap_or(s.header.timestamp_ns));
            if let Some(since) = self.unheard_since_ns {
                let ms = s.header.timestamp_ns.saturating_sub(since) as f64 / 1e6;
                if ms > first_command_timeout_ms(self.quiet_timeout_ms) {
                    self.unheard_since_ns = None;
                    news.push(News::Quiet(s, ms));
                }
            }
            let up = s.up != 0;
            if up && s.rtt_us > 0 {
                self.round_trips_us.record_us(s.rtt_us as f64);
            }
            if up != self.up() {
                if !up {
                    self.downs += 1;
                }
                news.push(if up { News::Up(s) } else { News::Down(s) });
            }
            if s.refused != 0 && self.latest.is_none_or(|l| l.refused == 0) {
                news.push(News::Refused(s));
            }
            self.latest = Some(s);
        }
        Ok(news)
    }

    /// Whether the link was up at the last status.
    fn up(&self) -> bool {
        self.latest.is_some_and(|s| s.up != 0)
    }

    pub fn report(&self) -> BridgeReport {
        let s = self.latest;
        BridgeReport {
            peer: s.map(|s| s.peer().to_string()).unwrap_or_default(),
            up_at_end: self.up(),
            downs: self.downs,
            round_trip_us: self.round_trips_us.summary(),
            pings: self.round_trips_us.len(),
            clock_offset_ms: s.map_or(0.0, |s| s.offset_ns as f64 / 1e6),
            samples_out: s.map_or(0, |s| s.sent),
            samples_in: s.map_or(0, |s| s.received),
            bytes_out: s.map_or(0, |s| s.bytes_out),
            bytes_in: s.map_or(0, |s| s.bytes_in),
            stale_dropped: s.map_or(0, |s| s.stale),
            rejected: s.map_or(0, |s| s.rejected),
        }
    }
}

/// The name a lost link goes by in the console's list of what is down.
fn down_name(bridge: &str) -> String {
    format!("link `{bridge}`")
}

impl Console {
    /// A lost link is a dead node for the policy behind it: the followers
    /// hold, and only the operator resumes, once the link is back.
    pub(super) fn poll_links(&mut self) -> anyhow::Result<()> {
        for i in 0..self.links.len() {
            let name = self.links[i].name.clone();
            let policy_mode = self.mode == Mode::Policy;
            for n in self.links[i].poll(policy_mode)? {
                match n {
                    News::Up(s) => {
                        let detail = format!(
                            "to `{}`, round trip {:.2} ms, its clock {:+.3} s from ours",
                            s.peer(),
                            s.rtt_us as f64 / 1e3,
                            s.offset_ns as f64 / 1e9
                        );
                        self.event(s.header.timestamp_ns, "link up", &name, &detail);
                        if self.links_down.remove(&down_name(&name)) && self.mode == Mode::Hold {
                            self.event(s.header.timestamp_ns, "waiting", "", "the operator resumes the policy (`p`)");
                        }
                    }
                    News::Down(s) => {
                        let detail = match s.why().contains(s.peer()) {
                            true => s.why().to_string(),
                            false => format!("`{}`: {}", s.peer(), s.why()),
                        };
                        self.event(s.header.timestamp_ns, "link down", &name, &detail);
                        self.links_down.insert(down_name(&name));
                        if self.mode == Mode::Policy && !self.serving {
                            self.set_mode(Mode::Hold, &format!("link `{name}` lost: {}", s.why()))?;
                        }
                    }
                    News::Quiet(s, ms) => {
                        let why = format!("the remote policy sent no command for {:.1} s", ms / 1e3);
                        self.event(s.header.timestamp_ns, "remote policy quiet", &name, &why);
                        if self.mode == Mode::Policy && !self.serving {
                            self.set_mode(Mode::Hold, &format!("{why} (link `{name}` up)"))?;
                        }
                    }
                    News::Refused(s) => {
                        let msg = format!("bridge `{name}` was refused by its peer: {}", s.why());
                        self.event(s.header.timestamp_ns, "link refused", &name, s.why());
                        if !self.failures.contains(&msg) {
                            self.failures.push(msg);
                            self.shared.finish();
                        }
                    }
                }
            }
            self.show_remote_policy(i);
        }
        Ok(())
    }

    /// The remote policy as a row of the window's node table, like a local node.
    fn show_remote_policy(&self, i: usize) {
        let l = &self.links[i];
        let behind = self.setup.policy.as_ref().and_then(|p| p.remote.as_deref()) == Some(l.name.as_str());
        let Some(s) = l.latest.filter(|_| behind) else { return };
        let detail = match l.up() {
            true => format!("at `{}`, round trip {:.1} ms", s.peer(), s.rtt_us as f64 / 1e3),
            false => s.why().to_string(),
        };
        self.shared.set_node(foresight_ui::NodeStatus {
            name: "policy".into(),
            kind: format!("remote, via {}", l.name),
            running: l.up(),
            restarts: l.downs,
            exit: Some(detail.clone()),
            last_lines: if l.up() { Vec::new() } else { vec![detail] },
        });
    }
}
