//! The disk tier: an embedded single-file store (redb: copy-on-write B-trees with
//! checksummed commits, so a crash leaves the last committed state readable) holding
//! encoded sectors by packed sector key.
//!
//! Writes go to a background thread in batches, so no tick waits for the disk; until a
//! batch is committed its blobs stay readable from an in-memory pending table (and
//! count as RAM). A failed write keeps the blob pending: nothing evicted is ever lost.

use crate::error::{EngineError, Result};
use occlude_core::keys::SectorKey;
use redb::{Database, ReadableTableMetadata, TableDefinition};
use rustc_hash::FxHashMap;
use std::path::{Path, PathBuf};
use std::sync::mpsc::{channel, Sender};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;

const SECTORS: TableDefinition<u64, &[u8]> = TableDefinition::new("sectors");

/// Pack a sector key into 64 bits (21 bits per axis, two's complement).
pub fn pack_sector_key(k: SectorKey) -> u64 {
    const M: u64 = (1 << 21) - 1;
    ((k.0.x as u64) & M) | (((k.0.y as u64) & M) << 21) | (((k.0.z as u64) & M) << 42)
}

enum Op {
    Put(u64, Arc<Vec<u8>>),
    Delete(u64),
    Flush(Sender<()>),
}

#[derive(Default)]
struct Shared {
    pending: FxHashMap<u64, Arc<Vec<u8>>>,
    pending_bytes: usize,
    last_error: Option<String>,
    written: u64,
}

/// The redb-backed sector store with a write-behind thread.
pub struct SectorStore {
    db: Arc<Database>,
    path: PathBuf,
    temporary: bool,
    shared: Arc<Mutex<Shared>>,
    tx: Option<Sender<Op>>,
    worker: Option<JoinHandle<()>>,
}

impl std::fmt::Debug for SectorStore {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SectorStore").field("path", &self.path).field("temporary", &self.temporary).finish()
    }
}

fn lock(m: &Mutex<Shared>) -> std::sync::MutexGuard<'_, Shared> {
    // A panic in the worker cannot leave the table half-updated; keep going.
    m.lock().unwrap_or_else(|e| e.into_inner())
}

impl SectorStore {
    /// Open (or create) a store file. A `temporary` store is deleted on drop.
    pub fn open(path: &Path, temporary: bool) -> Result<Self> {
        let db = Database::create(path).map_err(EngineError::store)?;
        {
            let w = db.begin_write().map_err(EngineError::store)?;
            w.open_table(SECTORS).map_err(EngineError::store)?;
            w.commit().map_err(EngineError::store)?;
        }
        let db = Arc::new(db);
        let shared = Arc::new(Mutex::new(Shared::default()));
        let (tx, rx) = channel::<Op>();
        let (wdb, wshared) = (db.clone(), shared.clone());
        let worker = std::thread::Builder::new()
            .name("occlude-store".into())
            .spawn(move || {
                while let Ok(first) = rx.recv() {
                    // Batch whatever is queued into one transaction.
                    let mut ops = vec![first];
                    while let Ok(op) = rx.try_recv() {
                        ops.push(op);
                    }
                    let mut acks = Vec::new();
                    let res = (|| -> std::result::Result<(), String> {
                        let w = wdb.begin_write().map_err(|e| e.to_string())?;
                        {
                            let mut t = w.open_table(SECTORS).map_err(|e| e.to_string())?;
                            for op in &ops {
                                match op {
                                    Op::Put(k, v) => {
                                        t.insert(*k, v.as_slice()).map_err(|e| e.to_string())?;
                                    }
                                    Op::Delete(k) => {
                                        t.remove(*k).map_err(|e| e.to_string())?;
                                    }
                                    Op::Flush(_) => {}
                                }
                            }
                        }
                        w.commit().map_err(|e| e.to_string())
                    })();
                    let mut s = lock(&wshared);
                    match res {
                        Ok(()) => {
                            for op in &ops {
                                if let Op::Put(k, v) = op {
                                    s.written += 1;
                                    if s.pending.get(k).is_some_and(|p| Arc::ptr_eq(p, v)) {
                                        s.pending.remove(k);
                                        s.pending_bytes -= v.len();
                                    }
                                }
                            }
                        }
                        Err(e) => s.last_error = Some(e),
                    }
                    drop(s);
                    for op in ops {
                        if let Op::Flush(ack) = op {
                            acks.push(ack);
                        }
                    }
                    for a in acks {
                        let _ = a.send(());
                    }
                }
            })
            .map_err(|e| EngineError::io(path, e))?;
        Ok(SectorStore { db, path: path.to_path_buf(), temporary, shared, tx: Some(tx), worker: Some(worker) })
    }

    /// A private store in the system temp folder, deleted on drop.
    pub fn temporary() -> Result<Self> {
        static COUNTER: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
        let n = COUNTER.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let t = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos());
        let path = std::env::temp_dir().join(format!("occlude-store-{}-{}-{}.redb", std::process::id(), t, n));
        Self::open(&path, true)
    }

    /// File path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    fn send(&self, op: Op) -> Result<()> {
        self.tx
            .as_ref()
            .and_then(|t| t.send(op).ok())
            .ok_or_else(|| EngineError::Store("store writer thread has stopped".into()))
    }

    /// Queue a blob for writing (readable at once).
    pub fn put(&self, key: SectorKey, blob: Vec<u8>) -> Result<()> {
        let k = pack_sector_key(key);
        let v = Arc::new(blob);
        {
            let mut s = lock(&self.shared);
            s.pending_bytes += v.len();
            if let Some(old) = s.pending.insert(k, v.clone()) {
                s.pending_bytes -= old.len();
            }
        }
        self.send(Op::Put(k, v))
    }

    /// Read a blob (pending or committed).
    pub fn get(&self, key: SectorKey) -> Result<Option<Vec<u8>>> {
        let k = pack_sector_key(key);
        if let Some(v) = lock(&self.shared).pending.get(&k) {
            return Ok(Some(v.as_ref().clone()));
        }
        let r = self.db.begin_read().map_err(EngineError::store)?;
        let t = r.open_table(SECTORS).map_err(EngineError::store)?;
        Ok(t.get(k).map_err(EngineError::store)?.map(|g| g.value().to_vec()))
    }

    /// Delete a blob.
    pub fn remove(&self, key: SectorKey) -> Result<()> {
        let k = pack_sector_key(key);
        {
            let mut s = lock(&self.shared);
            if let Some(old) = s.pending.remove(&k) {
                s.pending_bytes -= old.len();
            }
        }
        self.send(Op::Delete(k))
    }

    /// Wait until every queued write is committed; returns the last write error, if any.
    pub fn flush(&self) -> Result<()> {
        let (tx, rx) = channel();
        self.send(Op::Flush(tx))?;
        rx.recv().map_err(|_| EngineError::Store("store writer thread has stopped".into()))?;
        match lock(&self.shared).last_error.take() {
            Some(e) => Err(EngineError::Store(e)),
            None => Ok(()),
        }
    }

    /// Bytes of blobs not yet committed (held in RAM).
    pub fn pending_bytes(&self) -> usize {
        lock(&self.shared).pending_bytes
    }

    /// Committed entry count (after a flush).
    pub fn len(&self) -> Result<u64> {
        let r = self.db.begin_read().map_err(EngineError::store)?;
        let t = r.open_table(SECTORS).map_err(EngineError::store)?;
        t.len().map_err(EngineError::store)
    }

    /// True when the store holds no committed entry.
    pub fn is_empty(&self) -> Result<bool> {
        Ok(self.len()? == 0)
    }
}

impl Drop for SectorStore {
    fn drop(&mut self) {
        self.tx.take();
        if let Some(w) = self.worker.take() {
            let _ = w.join();
        }
        if self.temporary {
            let _ = std::fs::remove_file(&self.path);
        }
    }
}
