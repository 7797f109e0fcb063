//! The tract plumbing our ops share: an op is its shared plan (two ops are equal when they run
//! the same plan, so tract never merges two different ones), it shows in model dumps under its
//! name with its Debug line as the detail, and it is a typed op.

/// `ppgeo_op!(Type, "Name", plan_field)`: PartialEq, Eq and tract's `Op` for an op whose work
/// is held in `Arc` field `plan_field`.
macro_rules! ppgeo_op {
    ($op:ty, $name:literal, $plan:ident) => {
        impl PartialEq for $op {
            fn eq(&self, other: &Self) -> bool {
                std::sync::Arc::ptr_eq(&self.$plan, &other.$plan)
            }
        }

        impl Eq for $op {}

        impl Op for $op {
            fn name(&self) -> StaticName {
                $name.into()
            }

            fn info(&self) -> TractResult<Vec<String>> {
                Ok(vec![format!("{self:?}")])
            }

            op_as_typed_op!();
        }
    };
}
