//! Live progress for `WatchJob`: one `tokio::sync::watch` channel per job, fed by the runner
//! after every durable write, so a watcher always sees the latest recorded state.

use std::collections::HashMap;
use std::sync::Mutex;

use tokio::sync::watch;

use crate::store::JobRecord;

#[derive(Debug, Default)]
pub struct ProgressHub {
    channels: Mutex<HashMap<String, watch::Sender<JobRecord>>>,
}

impl ProgressHub {
    /// Publishes a job's new state to its watchers.
    pub fn publish(&self, record: &JobRecord) {
        let mut map = self.channels.lock().unwrap_or_else(|p| p.into_inner());
        match map.get(&record.id) {
            Some(tx) => {
                tx.send_replace(record.clone());
            }
            None => {
                map.insert(record.id.clone(), watch::channel(record.clone()).0);
            }
        }
    }

    /// A receiver of the job's state; `current` (read from the store by the caller) seeds the
    /// channel if nothing was published yet, and is replaced by anything newer.
    pub fn subscribe(&self, current: &JobRecord) -> watch::Receiver<JobRecord> {
        let mut map = self.channels.lock().unwrap_or_else(|p| p.into_inner());
        let tx = map.entry(current.id.clone()).or_insert_with(|| watch::channel(current.clone()).0);
        // The store's copy may be newer than the last publish (a restart publishes nothing
        // until the runner's first step).
        if tx.borrow().updated_unix_ms < current.updated_unix_ms
            || (current.status.is_terminal() && !tx.borrow().status.is_terminal())
        {
            tx.send_replace(current.clone());
        }
        tx.subscribe()
    }

    /// Receivers of the job's channel alive now: one per open `WatchJob` stream.
    pub fn watchers(&self, id: &str) -> usize {
        let map = self.channels.lock().unwrap_or_else(|p| p.into_inner());
        map.get(id).map_or(0, |tx| tx.receiver_count())
    }
}
