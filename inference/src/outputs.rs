//! What a forward pass gives: per-row outputs, action choices, LSTM rows.

/// One action choice.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Choice {
    /// The action index.
    pub action: usize,
    /// Its log-probability under the acting policy.
    pub log_prob: f32,
    /// The policy's value estimate of the observation.
    pub value: f32,
    /// The `(epoch, version)` of the weights that chose it: the acting
    /// weights, or under central inference the service's (these or newer).
    pub at: (u64, u64),
}

/// What the network made of a batch of observations, in their order.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Outputs {
    /// `log_softmax` of the logits, `num_actions` per observation.
    pub log_probs: Vec<f32>,
    /// The value estimates.
    pub values: Vec<f32>,
    /// A recurrent network's LSTM state after the step, `lstm_hidden`
    /// floats of h per observation (empty feed-forward).
    pub next_h: Vec<f32>,
    /// The same of c.
    pub next_c: Vec<f32>,
    /// The `(epoch, version)` of the weights that produced them.
    pub at: (u64, u64),
}

/// One environment's LSTM state as host rows: `h` and `c`, `lstm_hidden`
/// floats each (what a `RolloutChunk`'s `EnvSteps.lstm_hidden` /
/// `lstm_cell` carry).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LstmRows {
    /// The hidden state.
    pub h: Vec<f32>,
    /// The cell state.
    pub c: Vec<f32>,
}
