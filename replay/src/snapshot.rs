//! Snapshots: the whole store (frames, transitions, open episodes, priorities, rate-limiter
//! counters, the sampler's RNG) written to one checksummed file, then a completion marker.
//!
//! Layout of a snapshot directory: `snapshot-<generation>.bin` and, written only after the `.bin`
//! is complete, renamed into place and synced, `snapshot-<generation>.complete` holding its length
//! and CRC-32. Loading takes the newest generation whose marker exists and whose file matches it,
//! so a half-written snapshot (killed process, full disk) is never loaded. The two newest complete
//! generations are kept.
//!
//! Writing copies the store's index under the lock (reference-counted frames are not copied) and
//! serialises after releasing it: inserts and samples continue meanwhile.

use std::collections::VecDeque;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use pedreg_proto::v1::{ActorStats, EpisodeReport};
use prost::Message;
use rand_chacha::ChaCha8Rng;

use crate::store::{Counters, Cursor, Image, Slot, StoredFrame};
use crate::{ReplayConfig, ReplayError, ReplayStore};

const MAGIC: &[u8; 8] = b"PEDREGRS";
const END: &[u8; 8] = b"PEDREGEN";
const VERSION: u32 = 1;
/// Complete snapshots kept in a directory; older ones are removed after a new one completes.
pub const SNAPSHOTS_KEPT: usize = 2;

/// What to do when a snapshot was written under a different configuration.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum OnMismatch {
    /// Refuse to load, naming every difference (the default).
    #[default]
    Refuse,
    /// Load under the new configuration: evict the oldest to fit a smaller capacity or byte cap,
    /// rebuild priorities, and re-centre the rate limiter so it cannot start blocked both ways.
    /// A different frame shape is never adapted.
    Adapt,
}

/// Where a snapshot went and what it held.
#[derive(Debug, Clone, PartialEq)]
pub struct SnapshotInfo {
    pub path: PathBuf,
    pub generation: u64,
    pub transitions: u64,
    pub frames: u64,
    pub bytes: u64,
    pub crc32: u32,
    pub took: Duration,
}

/// The generations in `dir` that have a completion marker, oldest first.
pub(crate) fn generations(dir: &Path) -> Result<Vec<u64>, ReplayError> {
    let mut gens = Vec::new();
    let entries = match std::fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(gens),
        Err(e) => return Err(ReplayError::io(dir, e)),
    };
    for entry in entries {
        let entry = entry.map_err(|e| ReplayError::io(dir, e))?;
        let name = entry.file_name();
        let Some(name) = name.to_str() else { continue };
        if let Some(g) = name
            .strip_prefix("snapshot-")
            .and_then(|r| r.strip_suffix(".complete"))
            .and_then(|g| g.parse().ok())
        {
            gens.push(g);
        }
    }
    gens.sort_unstable();
    Ok(gens)
}

fn bin_path(dir: &Path, generation: u64) -> PathBuf {
    dir.join(format!("snapshot-{generation:010}.bin"))
}

fn marker_path(dir: &Path, generation: u64) -> PathBuf {
    dir.join(format!("snapshot-{generation:010}.complete"))
}

struct W(Vec<u8>);

impl W {
    fn u32(&mut self, v: u32) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn u64(&mut self, v: u64) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn f64(&mut self, v: f64) {
        self.u64(v.to_bits());
    }
    fn bytes(&mut self, b: &[u8]) {
        self.u64(b.len() as u64);
        self.0.extend_from_slice(b);
    }
}

struct R<'a>(&'a [u8]);

impl R<'_> {
    fn take(&mut self, n: usize) -> Result<&[u8], ReplayError> {
        if self.0.len() < n {
            return Err(ReplayError::Corrupt(format!(
                "truncated: {n} bytes wanted, {} left",
                self.0.len()
            )));
        }
        let (a, b) = self.0.split_at(n);
        self.0 = b;
        Ok(a)
    }
    fn u32(&mut self) -> Result<u32, ReplayError> {
        Ok(u32::from_le_bytes(
            self.take(4)?.try_into().expect("4 bytes"),
        ))
    }
    fn u64(&mut self) -> Result<u64, ReplayError> {
        Ok(u64::from_le_bytes(
            self.take(8)?.try_into().expect("8 bytes"),
        ))
    }
    fn f64(&mut self) -> Result<f64, ReplayError> {
        Ok(f64::from_bits(self.u64()?))
    }
    fn bytes(&mut self) -> Result<&[u8], ReplayError> {
        let n = self.u64()? as usize;
        self.take(n)
    }
    fn count(&mut self, max: usize) -> Result<usize, ReplayError> {
        let n = self.u64()? as usize;
        if n > max {
            return Err(ReplayError::Corrupt(format!(
                "count {n} is larger than possible ({max})"
            )));
        }
        Ok(n)
    }
}

impl Image {
    fn encode(&self) -> Result<Vec<u8>, ReplayError> {
        let mut w = W(Vec::with_capacity(
            64 + self
                .frames
                .iter()
                .map(|f| f.1.data.len() + 24)
                .sum::<usize>()
                + self.slots.len() * 64,
        ));
        w.0.extend_from_slice(MAGIC);
        w.u32(VERSION);
        let config = serde_json::to_vec(&self.config)
            .map_err(|e| ReplayError::Corrupt(format!("config does not serialise: {e}")))?;
        w.bytes(&config);
        let c = &self.counters;
        for v in [
            c.inserted_total,
            c.sampled_total,
            c.evicted_total,
            c.episodes_total,
            c.reports_dropped,
            self.rejected,
            c.insert_blocked.as_nanos() as u64,
            c.sample_blocked.as_nanos() as u64,
            self.next_key,
            self.next_frame_id,
        ] {
            w.u64(v);
        }
        w.f64(self.limiter_diff);
        w.f64(self.max_priority);
        w.0.extend_from_slice(&self.rng.get_seed());
        w.u64(self.rng.get_stream());
        w.0.extend_from_slice(&self.rng.get_word_pos().to_le_bytes());

        w.u64(self.frames.len() as u64);
        for (id, f) in &self.frames {
            w.u64(*id);
            w.u32(f.refs);
            w.bytes(&f.data);
        }
        w.u64(self.slots.len() as u64);
        for s in &self.slots {
            w.u64(s.key);
            w.u64(s.obs);
            w.u64(s.next);
            w.u64(s.weights_version);
            w.u64(s.episode);
            w.u32(s.actor_id);
            w.u32(s.env_id);
            w.u32(s.step);
            w.u32(s.reward.to_bits());
            // Bit 9 came later; snapshots from before it hold 0 there, so format 1 still reads.
            w.u32(
                u32::from(s.action) | (u32::from(s.done) << 8) | (u32::from(s.demonstration) << 9),
            );
        }
        w.u64(self.cursors.len() as u64);
        for ((a, e), c) in &self.cursors {
            w.u32(*a);
            w.u32(*e);
            w.u64(c.episode);
            w.u32(c.next_step);
            w.u64(c.last_frame);
        }
        w.u64(self.priorities.len() as u64);
        for p in &self.priorities {
            w.f64(*p);
        }
        w.u64(self.actors.len() as u64);
        for a in &self.actors {
            w.bytes(&a.encode_to_vec());
        }
        w.u64(self.reports.len() as u64);
        for r in &self.reports {
            w.bytes(&r.encode_to_vec());
        }
        let crc = crc32fast::hash(&w.0);
        w.u32(crc);
        w.0.extend_from_slice(END);
        Ok(w.0)
    }

    fn decode(bytes: &[u8]) -> Result<Self, ReplayError> {
        if bytes.len() < MAGIC.len() + 12 || &bytes[..8] != MAGIC {
            return Err(ReplayError::Corrupt("not a pedreg replay snapshot".into()));
        }
        let (body, tail) = bytes.split_at(bytes.len() - 12);
        if &tail[4..] != END {
            return Err(ReplayError::Corrupt(
                "end marker missing: file is truncated".into(),
            ));
        }
        let crc = u32::from_le_bytes(tail[..4].try_into().expect("4 bytes"));
        let actual = crc32fast::hash(body);
        if crc != actual {
            return Err(ReplayError::Corrupt(format!(
                "CRC-32 {actual:08x} but {crc:08x} recorded"
            )));
        }
        let mut r = R(&body[8..]);
        let version = r.u32()?;
        if version != VERSION {
            return Err(ReplayError::Corrupt(format!(
                "snapshot format {version}, this build reads {VERSION}"
            )));
        }
        let config: ReplayConfig = serde_json::from_slice(r.bytes()?)
            .map_err(|e| ReplayError::Corrupt(format!("config does not parse: {e}")))?;
        let mut v = [0u64; 10];
        for x in &mut v {
            *x = r.u64()?;
        }
        let counters = Counters {
            inserted_total: v[0],
            sampled_total: v[1],
            evicted_total: v[2],
            episodes_total: v[3],
            reports_dropped: v[4],
            insert_blocked: Duration::from_nanos(v[6]),
            sample_blocked: Duration::from_nanos(v[7]),
        };
        let limiter_diff = r.f64()?;
        let max_priority = r.f64()?;
        let seed: [u8; 32] = r.take(32)?.try_into().expect("32 bytes");
        let stream = r.u64()?;
        let word_pos = u128::from_le_bytes(r.take(16)?.try_into().expect("16 bytes"));
        let mut rng = <ChaCha8Rng as rand::SeedableRng>::from_seed(seed);
        rng.set_stream(stream);
        rng.set_word_pos(word_pos);

        let limit = bytes.len();
        let n = r.count(limit)?;
        let mut frames = Vec::with_capacity(n);
        for _ in 0..n {
            let id = r.u64()?;
            let refs = r.u32()?;
            let data: Arc<[u8]> = Arc::from(r.bytes()?);
            frames.push((id, StoredFrame { data, refs }));
        }
        let n = r.count(limit)?;
        let mut slots = VecDeque::with_capacity(n);
        for _ in 0..n {
            let key = r.u64()?;
            let obs = r.u64()?;
            let next = r.u64()?;
            let weights_version = r.u64()?;
            let episode = r.u64()?;
            let actor_id = r.u32()?;
            let env_id = r.u32()?;
            let step = r.u32()?;
            let reward = f32::from_bits(r.u32()?);
            let ad = r.u32()?;
            slots.push_back(Slot {
                key,
                obs,
                next,
                weights_version,
                episode,
                actor_id,
                env_id,
                step,
                reward,
                action: (ad & 0xff) as u8,
                done: ad & 0x100 != 0,
                demonstration: ad & 0x200 != 0,
            });
        }
        let n = r.count(limit)?;
        let mut cursors = Vec::with_capacity(n);
        for _ in 0..n {
            let a = r.u32()?;
            let e = r.u32()?;
            let episode = r.u64()?;
            let next_step = r.u32()?;
            let last_frame = r.u64()?;
            cursors.push((
                (a, e),
                Cursor {
                    episode,
                    next_step,
                    last_frame,
                },
            ));
        }
        let n = r.count(limit)?;
        let mut priorities = Vec::with_capacity(n);
        for _ in 0..n {
            priorities.push(r.f64()?);
        }
        let n = r.count(limit)?;
        let mut actors = Vec::with_capacity(n);
        for _ in 0..n {
            actors.push(
                ActorStats::decode(r.bytes()?)
                    .map_err(|e| ReplayError::Corrupt(format!("actor stats: {e}")))?,
            );
        }
        let n = r.count(limit)?;
        let mut reports = Vec::with_capacity(n);
        for _ in 0..n {
            reports.push(
                EpisodeReport::decode(r.bytes()?)
                    .map_err(|e| ReplayError::Corrupt(format!("episode report: {e}")))?,
            );
        }
        if !r.0.is_empty() {
            return Err(ReplayError::Corrupt(format!(
                "{} unexpected bytes before the end marker",
                r.0.len()
            )));
        }
        Ok(Self {
            config,
            counters,
            rejected: v[5],
            limiter_diff,
            max_priority,
            next_key: v[8],
            next_frame_id: v[9],
            rng,
            frames,
            slots,
            cursors,
            priorities,
            actors,
            reports,
        })
    }
}

/// The fields whose difference matters to a restored store (timeouts may change freely).
fn differences(saved: &ReplayConfig, wanted: &ReplayConfig) -> Vec<String> {
    let mut d = Vec::new();
    macro_rules! cmp {
        ($($f:ident),*) => {$(
            if saved.$f != wanted.$f {
                d.push(format!(
                    "{}: snapshot {:?}, requested {:?}",
                    stringify!($f),
                    saved.$f,
                    wanted.$f
                ));
            }
        )*};
    }
    cmp!(
        capacity,
        max_bytes,
        frame,
        prioritized,
        samples_per_insert,
        spi_tolerance,
        min_size_to_sample,
        max_actors,
        max_envs_per_actor
    );
    d
}

impl ReplayStore {
    /// Writes a snapshot into `dir` (created if missing) without stopping inserts and samples
    /// for the duration; returns where it went.
    pub fn write_snapshot(&self, dir: &Path) -> Result<SnapshotInfo, ReplayError> {
        let start = std::time::Instant::now();
        std::fs::create_dir_all(dir).map_err(|e| ReplayError::io(dir, e))?;
        let image = self.image();
        let bytes = image.encode()?;
        let crc32 = crc32fast::hash(&bytes);
        let generation = generations(dir)?.last().map_or(1, |g| g + 1);
        let path = bin_path(dir, generation);
        let tmp = dir.join(format!("snapshot-{generation:010}.bin.partial"));
        write_synced(&tmp, &bytes)?;
        std::fs::rename(&tmp, &path).map_err(|e| ReplayError::io(&path, e))?;
        let marker = marker_path(dir, generation);
        let marker_tmp = dir.join(format!("snapshot-{generation:010}.complete.partial"));
        write_synced(
            &marker_tmp,
            format!("len={} crc32={crc32:08x}\n", bytes.len()).as_bytes(),
        )?;
        std::fs::rename(&marker_tmp, &marker).map_err(|e| ReplayError::io(&marker, e))?;
        if let Ok(d) = std::fs::File::open(dir) {
            let _ = d.sync_all();
        }
        // Prune older generations (marker first, so a pruned file is never half-visible).
        let gens = generations(dir)?;
        if gens.len() > SNAPSHOTS_KEPT {
            for g in &gens[..gens.len() - SNAPSHOTS_KEPT] {
                let _ = std::fs::remove_file(marker_path(dir, *g));
                let _ = std::fs::remove_file(bin_path(dir, *g));
            }
        }
        let info = SnapshotInfo {
            path,
            generation,
            transitions: image.slots.len() as u64,
            frames: image.frames.len() as u64,
            bytes: bytes.len() as u64,
            crc32,
            took: start.elapsed(),
        };
        tracing::info!(
            generation,
            transitions = info.transitions,
            bytes = info.bytes,
            took_ms = info.took.as_millis() as u64,
            "replay snapshot written"
        );
        Ok(info)
    }

    /// Loads the newest complete snapshot from `dir`. A snapshot written under a different
    /// configuration is refused or adapted as `on_mismatch` says.
    pub fn load_snapshot(
        dir: &Path,
        config: ReplayConfig,
        on_mismatch: OnMismatch,
    ) -> Result<Self, ReplayError> {
        config.validate()?;
        let gens = generations(dir)?;
        let mut last_err = None;
        for &g in gens.iter().rev() {
            match read_checked(dir, g) {
                Ok(image) => return restore(image, config, on_mismatch),
                Err(e) => {
                    tracing::warn!(generation = g, error = %e, "skipping a bad replay snapshot");
                    last_err = Some(e);
                }
            }
        }
        Err(last_err.unwrap_or_else(|| ReplayError::NoSnapshot(dir.to_path_buf())))
    }
}

fn write_synced(path: &Path, bytes: &[u8]) -> Result<(), ReplayError> {
    let mut f = std::fs::File::create(path).map_err(|e| ReplayError::io(path, e))?;
    f.write_all(bytes).map_err(|e| ReplayError::io(path, e))?;
    f.sync_all().map_err(|e| ReplayError::io(path, e))
}

fn read_checked(dir: &Path, generation: u64) -> Result<Image, ReplayError> {
    let marker = marker_path(dir, generation);
    let text = std::fs::read_to_string(&marker).map_err(|e| ReplayError::io(&marker, e))?;
    let mut len = None;
    let mut crc = None;
    for part in text.split_whitespace() {
        if let Some(v) = part.strip_prefix("len=") {
            len = v.parse::<u64>().ok();
        } else if let Some(v) = part.strip_prefix("crc32=") {
            crc = u32::from_str_radix(v, 16).ok();
        }
    }
    let (Some(len), Some(crc)) = (len, crc) else {
        return Err(ReplayError::Corrupt(format!(
            "completion marker {} is unreadable",
            marker.display()
        )));
    };
    let path = bin_path(dir, generation);
    let bytes = std::fs::read(&path).map_err(|e| ReplayError::io(&path, e))?;
    if bytes.len() as u64 != len || crc32fast::hash(&bytes) != crc {
        return Err(ReplayError::Corrupt(format!(
            "{} does not match its completion marker (length or CRC)",
            path.display()
        )));
    }
    Image::decode(&bytes)
}

fn restore(
    image: Image,
    config: ReplayConfig,
    on_mismatch: OnMismatch,
) -> Result<ReplayStore, ReplayError> {
    let diffs = differences(&image.config, &config);
    if !diffs.is_empty() {
        if on_mismatch == OnMismatch::Refuse || image.config.frame != config.frame {
            let mut differences = diffs.join("; ");
            if image.config.frame != config.frame {
                differences.push_str(" (a different frame shape can never be adapted)");
            } else {
                differences
                    .push_str(" (load with OnMismatch::Adapt / --on-mismatch adapt to adapt)");
            }
            return Err(ReplayError::ConfigMismatch { differences });
        }
        tracing::warn!(differences = %diffs.join("; "), "adapting a replay snapshot to a new config");
    }
    ReplayStore::from_image(image, config)
}
