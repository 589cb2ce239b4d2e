//! The controller's status to the daemon, published from a thread of its own: iceoryx2
//! allocates a little for every sample it sends (its per-sample shared state), and the
//! control loop must not allocate. The loop hands each status over a bounded channel whose
//! slots exist from the start; a status that finds the channel full is dropped (the next
//! one follows 100 ms later).

use anyhow::{Context, Result};
use std::sync::mpsc::{Receiver, SyncSender, sync_channel};
use std::time::Duration;

pub struct StatusOutbox {
    tx: SyncSender<ipc::ControllerStatus>,
}

impl StatusOutbox {
    /// Open the status service of `instance` on a publishing thread.
    pub fn start(instance: &str) -> Result<StatusOutbox> {
        let (tx, rx) = sync_channel::<ipc::ControllerStatus>(8);
        let (ready_tx, ready_rx) = std::sync::mpsc::channel();
        let instance = instance.to_string();
        std::thread::Builder::new()
            .name("status".into())
            .spawn(move || publish(&instance, &rx, &ready_tx))
            .context("cannot start the status thread")?;
        ready_rx
            .recv()
            .context("the status thread died")?
            .context("controller status service")?;
        Ok(StatusOutbox { tx })
    }

    /// Hand a status to the publishing thread; never blocks, never allocates.
    pub fn send(&self, status: ipc::ControllerStatus) {
        let _ = self.tx.try_send(status);
    }
}

fn publish(
    instance: &str,
    rx: &Receiver<ipc::ControllerStatus>,
    ready: &std::sync::mpsc::Sender<Result<(), ipc::IpcError>>,
) {
    let setup = ipc::node("controller-status")
        .and_then(|node| ipc::status_publisher(&node, instance).map(|p| (node, p)));
    let (_node, publisher) = match setup {
        Ok(v) => {
            let _ = ready.send(Ok(()));
            v
        }
        Err(e) => {
            let _ = ready.send(Err(e));
            return;
        }
    };
    loop {
        match rx.recv_timeout(Duration::from_millis(500)) {
            Ok(status) => {
                if let Err(e) = ipc::send_status(&publisher, status) {
                    tracing::warn!("controller status: {e}");
                }
            }
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {}
            // The loop is done (its outbox dropped): so is this thread.
            Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => return,
        }
    }
}
