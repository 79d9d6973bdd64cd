//! [`algorithm_plugin!`]: how an algorithm's config becomes the framework's [`AlgorithmConfig`]
//! plugin, written once for the six algorithms of this crate (four, and two autograd references).
//!
//! [`AlgorithmConfig`]: d2q_framework::AlgorithmConfig

/// Implements [`d2q_framework::AlgorithmConfig`] for an algorithm's config and registers it:
///
/// ```text
/// algorithm_plugin!("td3", Td3Config, "one line for `d2q list`",
///                   critics: 2, bounds: [ActorCriticConfig::BOUNDS, ...],
///                   precisions: ActorCriticConfig::resolve_precisions, build: Td3::new);
/// ```
///
/// The config has an inherent `validate(&self) -> Result<(), ConfigError>` and its shared
/// hyperparameters in `self.common` (its memory needs are the networks of `critics` critics
/// and the replay buffer); `bounds` lists the `Bound` arrays of its parts; `precisions(common,
/// device)` settles its `"auto"` precisions (bf16 where the machine has it, or float32 for an
/// algorithm that computes in float32 only); `build(ctx, config)` makes its agent. A macro
/// because typetag registers one concrete type per `impl` block, so no generic impl can stand
/// for them all, and the six impls would otherwise be one text written six times.
macro_rules! algorithm_plugin {
    ($name:literal, $config:ty, $description:literal, critics: $critics:literal, bounds: [$($bounds:expr),+ $(,)?], precisions: $precisions:path, build: $build:path $(,)?) => {
        #[typetag::serde(name = $name)]
        impl d2q_framework::AlgorithmConfig for $config {
            fn description(&self) -> &'static str {
                $description
            }

            fn validate(&self) -> Result<(), d2q_framework::ConfigError> {
                <$config>::validate(self)
            }

            fn memory_needs(&self, obs_dim: usize, act_dim: usize) -> Vec<d2q_framework::api::memory::MemoryNeed> {
                self.common.memory_needs(obs_dim, act_dim, $critics)
            }

            fn bounds(&self) -> Vec<d2q_framework::config::Bound> {
                [$(&$bounds[..]),+].concat()
            }

            fn resolve_for(&mut self, device: tch::Device) {
                $precisions(&mut self.common, device)
            }

            fn build(&self, ctx: &d2q_framework::AgentContext) -> Result<Box<dyn d2q_framework::Agent>, d2q_framework::ConfigError> {
                Ok(Box::new($build(ctx, self.clone())?))
            }
        }

        d2q_framework::inventory::submit! { d2q_framework::AlgorithmPlugin::of::<$config>() }
    };
}
pub(crate) use algorithm_plugin;
