// Tensor layout, written once: tokens x channels, row-major Eigen matrices.
// N x 3 positions likewise. Row vectors hold per-channel parameters.
#pragma once
#include <Eigen/Core>

namespace st {

using Index = Eigen::Index;

template <class T>
using Mat = Eigen::Matrix<T, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
template <class T>
using RowVec = Eigen::Matrix<T, 1, Eigen::Dynamic>;

template <class T>
using MatMap = Eigen::Map<Mat<T>>;
template <class T>
using CMatMap = Eigen::Map<const Mat<T>>;
template <class T>
using VecMap = Eigen::Map<RowVec<T>>;
template <class T>
using CVecMap = Eigen::Map<const RowVec<T>>;

/// A writable view on (a block of) a row-major matrix.
template <class T>
using MatRef = Eigen::Ref<Mat<T>>;
/// A read-only view on (a block of) a row-major matrix.
template <class T>
using CMatRef = Eigen::Ref<const Mat<T>>;

using MatF = Mat<float>;
using MatD = Mat<double>;

}  // namespace st
