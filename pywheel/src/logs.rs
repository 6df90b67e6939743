//! The episode-log half of the wheel: `segdoom.logs`' MCAP reader and the
//! step messages it yields (`CaptureFrame`, `GameVariables`).

use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::path::PathBuf;

use pyo3::exceptions::{PyOSError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyBytes;
use segdoom_proto::v1;

use super::{Input, PyEncodedFrame};


/// The game variables of a step (`segdoom.v1.GameVariables`).
#[pyclass(frozen, get_all, module = "segdoom._native")]
pub(crate) struct GameVariables {
    frags: f32,
    deaths: f32,
    health: f32,
    armor: f32,
    damage_count: f32,
    selected_weapon: f32,
    selected_weapon_ammo: f32,
    position_x: f32,
    position_y: f32,
    angle: f32,
    ammo: Vec<f32>,
    dead: bool,
}

/// The scalar fields, in the order `GameVariables.NAMES` lists them.
const GAME_VARIABLE_NAMES: [&str; 11] = [
    "frags",
    "deaths",
    "health",
    "armor",
    "damage_count",
    "selected_weapon",
    "selected_weapon_ammo",
    "position_x",
    "position_y",
    "angle",
    "dead",
];

impl From<v1::GameVariables> for GameVariables {
    fn from(g: v1::GameVariables) -> Self {
        Self {
            frags: g.frags,
            deaths: g.deaths,
            health: g.health,
            armor: g.armor,
            damage_count: g.damage_count,
            selected_weapon: g.selected_weapon,
            selected_weapon_ammo: g.selected_weapon_ammo,
            position_x: g.position_x,
            position_y: g.position_y,
            angle: g.angle,
            ammo: g.ammo,
            dead: g.dead,
        }
    }
}

#[pymethods]
impl GameVariables {
    /// The scalar variables as floats, in `NAMES` order (dead as 0/1).
    fn values(&self) -> Vec<f32> {
        vec![
            self.frags,
            self.deaths,
            self.health,
            self.armor,
            self.damage_count,
            self.selected_weapon,
            self.selected_weapon_ammo,
            self.position_x,
            self.position_y,
            self.angle,
            f32::from(u8::from(self.dead)),
        ]
    }

    #[classattr]
    #[allow(non_snake_case)]
    fn NAMES() -> Vec<&'static str> {
        GAME_VARIABLE_NAMES.to_vec()
    }

    fn __repr__(&self) -> String {
        format!(
            "GameVariables(frags={}, deaths={}, health={}, armor={}, position=({}, {}), angle={}, dead={})",
            self.frags, self.deaths, self.health, self.armor, self.position_x, self.position_y, self.angle, self.dead
        )
    }
}

/// One environment step as a capturing actor saw it (`segdoom.v1.CaptureFrame`).
#[pyclass(frozen, get_all, module = "segdoom._native")]
pub(crate) struct CaptureFrame {
    actor_id: String,
    run_id: String,
    env_index: u32,
    episode: u64,
    step: u32,
    rgb: Option<Py<PyEncodedFrame>>,
    ss: Option<Py<PyEncodedFrame>>,
    action: u32,
    reward: f32,
    game_variables: Option<Py<GameVariables>>,
    observation_variables: Option<Py<GameVariables>>,
    episode_start: bool,
    episode_end: bool,
    timestamp_ns: u64,
    policy_version: u64,
}

#[pymethods]
impl CaptureFrame {
    /// Parses a serialised `segdoom.v1.CaptureFrame` (frames are checked
    /// when decoded).
    #[staticmethod]
    fn from_bytes(py: Python<'_>, data: &Bound<'_, PyAny>) -> PyResult<Self> {
        let input = Input::get(data, "data")?;
        let m = segdoom_proto::decode::<v1::CaptureFrame>(input.bytes())
            .map_err(|e| PyValueError::new_err(format!("not a CaptureFrame: {e}")))?;
        let frame = |f: Option<v1::EncodedFrame>| f.map(|inner| Py::new(py, PyEncodedFrame { inner })).transpose();
        let vars = |g: Option<v1::GameVariables>| g.map(|g| Py::new(py, GameVariables::from(g))).transpose();
        Ok(Self {
            actor_id: m.actor_id,
            run_id: m.run_id,
            env_index: m.env_index,
            episode: m.episode,
            step: m.step,
            rgb: frame(m.rgb)?,
            ss: frame(m.ss)?,
            action: m.action,
            reward: m.reward,
            game_variables: vars(m.game_variables)?,
            observation_variables: vars(m.observation_variables)?,
            episode_start: m.episode_start,
            episode_end: m.episode_end,
            timestamp_ns: m.timestamp_ns,
            policy_version: m.policy_version,
        })
    }

    fn __repr__(&self) -> String {
        format!(
            "CaptureFrame(actor_id={:?}, env_index={}, episode={}, step={}, action={}, reward={})",
            self.actor_id, self.env_index, self.episode, self.step, self.action, self.reward
        )
    }
}

/// The MCAP magic every file starts (and a complete one ends) with.
const MAGIC: &[u8] = b"\x89MCAP0\r\n";

/// The message types a segdoom log may hold (eplog's `read::KNOWN_TYPES`:
/// the wheel does not link eplog, which pulls in zenoh for its recorder).
const KNOWN_TYPES: [&str; 7] = [
    "segdoom.v1.RolloutChunk",
    "segdoom.v1.PolicyWeights",
    "segdoom.v1.EpisodeSummary",
    "segdoom.v1.CaptureFrame",
    "segdoom.v1.ComponentStats",
    "foxglove.RawImage",
    "foxglove.CompressedImage",
];

/// One message as `LogReader` yields it: topic, message type, log time, data.
type LogItem<'py> = (String, String, u64, Bound<'py, PyBytes>);

/// Streams the messages of a segdoom MCAP log in file order, reading the
/// file chunk by chunk (memory follows the largest chunk, not the file).
///
/// Same rules as eplog's reader: a file cut off by a crash (no footer, a
/// half-written chunk) yields every message of its complete chunks and then
/// sets `truncated` to why it ended early; a file that is not a segdoom log
/// (not MCAP, a channel without a schema, a non-protobuf schema, an unknown
/// message type) raises `ValueError` naming the file.
#[pyclass(module = "segdoom._native")]
pub(crate) struct LogReader {
    path: PathBuf,
    // A Mutex because pyclasses must be Sync and mcap's decompressors are
    // only Send; `next` holds it for one message.
    reader: std::sync::Mutex<Option<mcap::io::MessageReader<BufReader<File>>>>,
    ends_with_magic: bool,
    truncated: Option<String>,
    count: u64,
}

impl LogReader {
    fn format_err(&self, message: String) -> PyErr {
        PyValueError::new_err(format!("{}: {message}", self.path.display()))
    }
}

#[pymethods]
impl LogReader {
    #[new]
    fn new(path: PathBuf) -> PyResult<Self> {
        let io = |e: std::io::Error| PyOSError::new_err(format!("{}: {e}", path.display()));
        let mut file = File::open(&path).map_err(io)?;
        let len = file.metadata().map_err(io)?.len();
        let mut head = Vec::with_capacity(MAGIC.len());
        (&mut file).take(MAGIC.len() as u64).read_to_end(&mut head).map_err(io)?;
        if head != MAGIC {
            let hex: String = head.iter().map(|b| format!("{b:02x}")).collect();
            return Err(PyValueError::new_err(format!(
                "{}: not an MCAP file (it starts with {hex:?}, MCAP files start with 894d434150300d0a)",
                path.display()
            )));
        }
        // A finished file ends with its footer and the magic; eplog counts
        // one that ends anywhere else as cut off even when it stops at a
        // record boundary.
        let mut tail = Vec::with_capacity(MAGIC.len());
        if len >= 2 * MAGIC.len() as u64 {
            file.seek(SeekFrom::End(-(MAGIC.len() as i64))).map_err(io)?;
            (&mut file).take(MAGIC.len() as u64).read_to_end(&mut tail).map_err(io)?;
        }
        file.seek(SeekFrom::Start(0)).map_err(io)?;
        // eplog reads with IgnoreEndMagic: the stream ends at the data end
        // record, so the summary is not re-checked.
        let options = mcap::sans_io::LinearReaderOptions::default().with_skip_end_magic(true);
        let reader = mcap::io::MessageReader::new_with_options(BufReader::with_capacity(1 << 20, file), options);
        Ok(Self {
            path,
            reader: std::sync::Mutex::new(Some(reader)),
            ends_with_magic: tail == MAGIC,
            truncated: None,
            count: 0,
        })
    }

    fn __iter__(slf: PyRef<'_, Self>) -> PyRef<'_, Self> {
        slf
    }

    /// The next message as `(topic, message_type, log_time_ns, data)`.
    fn __next__<'py>(&mut self, py: Python<'py>) -> PyResult<Option<LogItem<'py>>> {
        let mut guard = self.reader.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        let Some(reader) = guard.as_mut() else { return Ok(None) };
        let m = match reader.next() {
            Some(Ok(m)) => m,
            Some(Err(e)) => {
                self.truncated = Some(e.to_string());
                *guard = None;
                return Ok(None);
            }
            None => {
                if !self.ends_with_magic {
                    self.truncated = Some("no summary or footer after its last complete chunk".into());
                }
                *guard = None;
                return Ok(None);
            }
        };
        let Some(schema) = m.channel.schema.as_ref() else {
            *guard = None;
            return Err(self.format_err(format!("channel {:?} has no schema: not written by segdoom", m.channel.topic)));
        };
        if schema.encoding != "protobuf" || m.channel.message_encoding != "protobuf" {
            let msg = format!(
                "channel {:?} is {:?} with a {:?} schema; segdoom logs are protobuf",
                m.channel.topic, m.channel.message_encoding, schema.encoding
            );
            *guard = None;
            return Err(self.format_err(msg));
        }
        if !KNOWN_TYPES.contains(&schema.name.as_str()) {
            let msg =
                format!("channel {:?} carries {:?}, which is no segdoom message type", m.channel.topic, schema.name);
            *guard = None;
            return Err(self.format_err(msg));
        }
        self.count += 1;
        Ok(Some((m.channel.topic.clone(), schema.name.clone(), m.log_time, PyBytes::new(py, &m.data))))
    }

    /// Why the file ended early (set once iteration has stopped), or None.
    #[getter]
    fn truncated(&self) -> Option<String> {
        self.truncated.clone()
    }

    /// Messages read so far.
    #[getter]
    fn count(&self) -> u64 {
        self.count
    }

    /// The file.
    #[getter]
    fn path(&self) -> PathBuf {
        self.path.clone()
    }
}
